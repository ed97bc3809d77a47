"""Token choice for the ``hf`` backend: banned vision placeholders and :class:`_Pick`, which chooses each next
token (greedy or seeded sampling) and records its log-probability, for ``generate`` and the decode loop alike."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


BANNED = -1e9  # logit added to tokens the policy may not emit (finite: entropy stays defined)


def _ban(logits: Tensor, banned: Tensor) -> Tensor:
    """``logits`` [..., V] with the vision placeholder tokens pushed to ``BANNED`` (never emitted: a
    placeholder inside a completion would be read as an image slot when the completion is scored)."""
    return logits.index_fill(-1, banned.to(logits.device), BANNED) if banned.numel() else logits


class _Pick:
    """A logits processor for ``generate`` that chooses each next token itself (greedy, or sampled from a
    per-row generator) and records its log-probability under ``log_softmax(logits / temperature)``; it masks
    every other token so the greedy step of ``generate`` takes the choice.

    Choices stay on the logits' device (no copy to the host per step) except where sampling draws on CPU
    generators: on CPU always, and on CUDA when no seeds are given. Seeded sampling on CUDA uses one CUDA
    generator per row (Gumbel-max with exponential noise), so a row's tokens depend on its seed only, never on
    the batch around it; they differ from the CPU draws of the same seed."""

    def __init__(self, sample: bool, temperature: float, seeds: list[int] | None,
                 shared: torch.Generator, banned: Tensor):
        self.sample, self.t, self.seeds, self.shared, self.banned = sample, temperature, seeds, shared, banned
        self.gens: list[torch.Generator] | None = None
        self.ids: list[Tensor] = []
        self.lps: list[Tensor] = []

    def _generators(self, device: torch.device) -> list[torch.Generator] | None:
        if self.gens is None and self.seeds is not None:
            self.gens = [torch.Generator(device=device).manual_seed(int(s)) for s in self.seeds]
        return self.gens

    def __call__(self, input_ids: Tensor, scores: Tensor) -> Tensor:
        nxt = self.choose(scores)
        out = torch.full_like(scores, float("-inf"))
        out.scatter_(1, nxt[:, None], 0.0)
        return out

    def choose(self, scores: Tensor) -> Tensor:
        """[B] the next token of each row from its logits [B, V] (recorded with its log-probability)."""
        if self.banned.device != scores.device:  # moved once: a blocking copy each step would wait for the GPU
            self.banned = self.banned.to(scores.device)
        scores = _ban(scores.float(), self.banned)
        logp = F.log_softmax(scores / (self.t if self.sample else 1.0), dim=-1)
        if not self.sample:  # greedy
            nxt = logp.argmax(-1)
        elif logp.is_cuda and self.seeds is not None:  # argmax(log p - log E), E ~ Exp(1): a draw from p
            gens = self._generators(logp.device)
            noise = torch.stack([torch.empty(logp.shape[1], device=logp.device).exponential_(generator=g)
                                 for g in gens])
            nxt = (logp - noise.log()).argmax(-1)
        else:  # CPU generators (the same tokens on any device, up to the logits)
            cpu = logp.cpu()
            gens = self._generators(torch.device("cpu"))
            if gens is not None:
                nxt = torch.stack([torch.multinomial(cpu[i].exp(), 1, generator=g)[0] for i, g in enumerate(gens)])
            else:
                nxt = torch.multinomial(cpu.exp(), 1, generator=self.shared)[:, 0]
            nxt = nxt.to(logp.device)
        self.ids.append(nxt)
        self.lps.append(logp.gather(1, nxt[:, None])[:, 0])
        return nxt


__all__ = ["BANNED", "_Pick", "_ban"]
