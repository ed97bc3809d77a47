"""Scoring completions by teacher forcing, and parameter bookkeeping, shared by the model backends (tiny, hf)."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from robosteer.planners.base import Completion, PlannerRequest


def pad_targets(seqs: list[list[int]], t: int) -> Tensor:
    """[B, t] target ids, -1 past each sequence's end."""
    tgt = np.full((len(seqs), t), -1, np.int64)
    for i, s in enumerate(seqs):
        tgt[i, : len(s)] = s
    return torch.from_numpy(tgt)


class TeacherForced:
    """The shared half of :class:`~robosteer.planners.base.TrainablePlanner`: ``logprobs`` and ``token_stats``
    from a backend's ``_teacher_forced(requests, seqs) -> (logits [B, T, V], mask [B, T])``;
    ``trainable_parameters`` and ``parameter_counts`` over its torch module ``self.model``; the unseeded
    sampler's state (``self._gen``); the KL reference as a frozen copy of the source checkpoint (backends that
    share weights with their reference override :meth:`reference_for`)."""

    def sampler_state(self) -> Tensor:
        return self._gen.get_state()

    def set_sampler_state(self, state: Tensor) -> None:
        self._gen.set_state(state)

    def reference_for(self, source: str, device=None):  # noqa: ANN001, ANN201
        from robosteer.planners.base import load_planner

        ref = load_planner(source)
        return (ref.to(device) if device is not None else ref).reference()

    def trainable_parameters(self) -> list[torch.nn.Parameter]:
        return [p for p in self.model.parameters() if p.requires_grad]

    def parameter_counts(self) -> dict[str, int]:
        train = sum(p.numel() for p in self.model.parameters() if p.requires_grad)
        total = sum(p.numel() for p in self.model.parameters())
        return {"trainable": train, "frozen": total - train, "total": total}

    def _teacher_forced(self, requests: list[PlannerRequest], seqs: list[list[int]]) -> tuple[Tensor, Tensor]:
        raise NotImplementedError

    def logprobs(self, requests: list[PlannerRequest], completions: list[Completion] | list[list[int]],
                 temperature: float = 1.0) -> Tensor:
        """Per-token log-probabilities of each completion, with gradient: [B, T] (0 past each length).

        ``completions`` are :class:`Completion` objects (their ``token_ids``) or raw id lists.
        """
        seqs = [c.token_ids if isinstance(c, Completion) else list(c) for c in completions]
        logits, tmask = self._teacher_forced(requests, seqs)
        logp = F.log_softmax(logits / temperature, dim=-1)
        tgt = pad_targets(seqs, logits.shape[1]).to(logits.device)
        return logp.gather(-1, tgt.clamp(min=0)[..., None])[..., 0] * tmask

    def token_stats(self, requests: list[PlannerRequest], seqs: list[list[int]]) -> dict[str, Tensor]:
        """Teacher-forced logits [B, T, V], targets [B, T] (-1 padded) and mask, for SFT and the RL losses."""
        logits, tmask = self._teacher_forced(requests, seqs)
        return {"logits": logits, "targets": pad_targets(seqs, logits.shape[1]).to(logits.device), "mask": tmask}
