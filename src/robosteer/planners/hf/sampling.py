"""Token choice for the ``hf`` backend: banned vision placeholders and :class:`_Pick`, which chooses each next
token (greedy or seeded sampling) and records its log-probability, for ``generate`` and the decode loop alike."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from robosteer.planners.noise import exp_noise, race, row_keys, token_codes


BANNED = -1e9  # logit added to tokens the policy may not emit (finite: entropy stays defined)


def _ban(logits: Tensor, banned: Tensor) -> Tensor:
    """``logits`` [..., V] with the vision placeholder tokens pushed to ``BANNED`` (never emitted: a
    placeholder inside a completion would be read as an image slot when the completion is scored)."""
    return logits.index_fill(-1, banned.to(logits.device), BANNED) if banned.numel() else logits


class _Pick:
    """A logits processor for ``generate`` that chooses each next token itself (greedy, or sampled with each
    row's own seed) and records its log-probability under ``log_softmax(logits / temperature)``; it masks
    every other token so the greedy step of ``generate`` takes the choice.

    Seeded sampling is the exponential race over the counter-based noise of :mod:`robosteer.planners.noise`
    (token ``t`` of a row reads the noise of its seed and ``t``), the tiny backend's: a row's tokens depend on its
    seed only, never on the batch around it, and are the same on the CPU and on a GPU up to the logits; on a GPU
    the noise is computed there, so choices stay on the device. An unseeded sample draws from one CPU generator
    for the batch."""

    def __init__(self, sample: bool, temperature: float, seeds: list[int] | None,
                 shared: torch.Generator, banned: Tensor):
        self.sample, self.t, self.seeds, self.shared, self.banned = sample, temperature, seeds, shared, banned
        self.keys: Tensor | None = None
        self.codes: Tensor | None = None
        self.step = 0  # the token index every row draws next
        self.ids: list[Tensor] = []
        self.lps: list[Tensor] = []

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
        elif self.seeds is not None:  # the race over each row's noise of (seed, token index): a draw from p
            if self.keys is None or self.keys.device != logp.device or self.codes.numel() != logp.shape[1]:
                self.keys = row_keys(self.seeds, logp.device)
                self.codes = token_codes(logp.shape[1], logp.device)
            nxt = race(logp.exp(), exp_noise(self.keys, self.step, self.codes))
        else:  # one CPU generator for the batch
            nxt = torch.multinomial(logp.cpu().exp(), 1, generator=self.shared)[:, 0].to(logp.device)
        self.step += 1
        self.ids.append(nxt)
        self.lps.append(logp.gather(1, nxt[:, None])[:, 0])
        return nxt


__all__ = ["BANNED", "_Pick", "_ban"]
