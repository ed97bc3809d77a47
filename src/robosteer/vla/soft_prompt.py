"""SoftPromptModule: K learnable vectors added to the first K language-token embeddings of a frozen VLA.

"Lightweight Adaptation of Pretrained Robot Manipulation Systems", section 4.2.1, eq. 5:
``e'_k = e_k + phi_k`` for k = 1..K, phi zero-initialised, so the frozen policy is unchanged at step 0 and
positions (RoPE) are untouched. The vectors reach the model through a forward hook on
``model.get_input_embeddings()``: any Hugging Face model that embeds ``input_ids`` there works, OpenVLA
included (it embeds the text, then inserts the image patches after BOS, so "the first K language tokens" are
the K tokens after BOS in ``input_ids``).

The hook finds each row's BOS in the ``input_ids`` it embeds and adds phi to the K tokens after it, skipping
padding (``pad_id``) and action tokens (ids from ``first_action_id`` on: a prompt shorter than K must not
steer the action tokens a teacher-forced pass appends, or training would score tokens under a different
prompt than the one that sampled them), so left-padded batches and batches padded between BOS and the text
both work; a call
whose rows hold no BOS (a decode step with a KV cache) is left alone, so the prompt is steered once, at
prefill.

``mode="prepend"`` is the other way (peft's prompt tuning): K extra embeddings inserted after BOS, which shifts
every later position; :meth:`SoftPromptModule.prepend` applies it to embeddings and their attention mask, so a
study can show what shifting positions does to a frozen policy at initialisation.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from robosteer.errors import RobosteerError

MODES = ("add", "prepend")


class SoftPromptModule(nn.Module):
    """``phi``: ``[K, d]``, zero-initialised; the only trainable parameters while attached."""

    def __init__(self, k: int = 16, dim: int = 4096, mode: str = "add"):
        super().__init__()
        if k < 1 or dim < 1:
            raise RobosteerError(f"a soft prompt needs K >= 1 vectors of d >= 1, got K={k}, d={dim}")
        if mode not in MODES:
            raise RobosteerError(f"unknown soft-prompt mode {mode!r}; choose add or prepend")
        self.k, self.dim, self.mode = int(k), int(dim), mode
        self.phi = nn.Parameter(torch.zeros(self.k, self.dim))
        self._handle: Any = None
        self.bos_id: int | None = None
        self.pad_id: int | None = None
        self.first_action_id: int | None = None

    def attach(self, model: Any, bos_id: int, pad_id: int | None = None,
               first_action_id: int | None = None) -> "SoftPromptModule":
        """Hook the model's input embedding layer (``mode="add"``); every base weight is frozen."""
        emb = model.get_input_embeddings()
        if emb.embedding_dim != self.dim:
            raise RobosteerError(f"soft prompt of width {self.dim} for a model of width {emb.embedding_dim}: the "
                                 f"checkpoint was made for another model size")
        for p in model.parameters():
            p.requires_grad_(False)
        self.detach()
        self.bos_id = int(bos_id)
        self.pad_id = None if pad_id is None else int(pad_id)
        self.first_action_id = None if first_action_id is None else int(first_action_id)
        if self.mode == "add":
            self._handle = emb.register_forward_hook(self._add)
        return self

    def detach(self) -> None:
        if self._handle is not None:
            self._handle.remove()
            self._handle = None

    def _starts(self, input_ids: Tensor) -> Tensor:
        """[B] the position after each row's first BOS (-1 where a row has none)."""
        is_bos = input_ids == self.bos_id
        first = is_bos.int().argmax(1)
        return torch.where(is_bos.any(1), first + 1, torch.full_like(first, -1))

    def _add(self, module: nn.Module, inputs: tuple, out: Tensor) -> Tensor:
        ids = inputs[0]
        if ids.dim() != 2 or ids.shape[1] == 1:  # one token per row (a decode step) holds no token after a BOS;
            return out  # said without reading the ids, so a CUDA graph can capture the step
        is_bos = ids == self.bos_id  # a row without BOS adds nothing (no host read: a CUDA graph may capture it)
        seen = is_bos.int().cumsum(1)
        after = (seen > 0) & ~(is_bos & (seen == 1))  # after the first BOS
        if self.pad_id is not None:
            after &= ids != self.pad_id
        if self.first_action_id is not None:
            after &= ids < self.first_action_id
        rank = after.int().cumsum(1) - 1  # 0 for the first text token after BOS
        sel = after & (rank < self.k)  # a prompt shorter than K tokens takes the first vectors only
        # a one-hot product rather than an indexed write: its gradient is a matmul, the same sum in the same
        # order on every run (an index's backward scatter-adds, which threads may order differently)
        onehot = torch.nn.functional.one_hot(rank.clamp(0, self.k - 1), self.k) * sel[..., None]
        return out + onehot.to(out.dtype) @ self.phi.to(out.dtype)

    def prepend(self, embeds: Tensor, attention_mask: Tensor, input_ids: Tensor) -> tuple[Tensor, Tensor]:
        """``mode="prepend"``: ``[B, T, d]`` embeddings and ``[B, T]`` mask with phi inserted after each row's BOS
        -> ``[B, T + K, d]`` and ``[B, T + K]``. Rows without BOS get the vectors at the front."""
        starts = self._starts(input_ids).clamp(min=0)
        b = embeds.shape[0]
        out, masks = [], []
        for i in range(b):
            s = int(starts[i])
            out.append(torch.cat([embeds[i, :s], self.phi.to(embeds.dtype), embeds[i, s:]], 0))
            masks.append(torch.cat([attention_mask[i, :s], attention_mask.new_ones(self.k), attention_mask[i, s:]]))
        return torch.stack(out), torch.stack(masks)

    def parameter_count(self) -> int:
        return self.phi.numel()


__all__ = ["MODES", "SoftPromptModule"]
