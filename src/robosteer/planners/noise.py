"""Counter-based sampling noise: a seeded row's draws as a pure function of (seed, token index, token id).

A seeded sample of token ``t`` of a row picks ``argmax(p / E)`` where ``E`` is a vector of ``Exp(1)`` draws
(the exponential race: the chosen token is distributed as ``p``). Drawing ``E`` from one generator per row makes
a row's tokens depend on its seed alone, but costs a host call per row per token and has to reach the device as
a copy. Here ``E`` is computed from integers instead: a 32-bit mix (``lowbias32``, two rounds) of the row's key,
the token index and the token id, made uniform on 23 bits and mapped through ``-log``. Integer arithmetic is
exact on every device, so the same seed draws the same noise on the CPU and on a GPU, alone or in any batch, and
a CUDA graph can compute it inside its captured step from a device-held token index.

Every product below stays under 2**63 (a 32-bit value times a constant under 2**27, or a small index times a
32-bit constant), so int64 holds each step exactly.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
import torch
from torch import Tensor

M32 = 0xFFFFFFFF
_MUL = 0x45D9F3B  # lowbias32's multiplier (< 2**27)
_GOLD = 0x9E3779B1  # spreads token indices
_TOKEN = 0x85EBCA6B  # spreads token ids


def _mix(x: Any) -> Any:
    """A 32-bit integer mix of ``x`` (an int64 tensor or uint64 array holding values in [0, 2**32))."""
    x = (((x >> 16) ^ x) * _MUL) & M32
    x = (((x >> 16) ^ x) * _MUL) & M32
    return (x >> 16) ^ x


def row_keys(seeds: Sequence[int], device: torch.device | str = "cpu") -> Tensor:
    """int64 [B]: each row's 32-bit key from its seed (any non-negative integer; the low 62 bits count)."""
    s = torch.tensor([int(v) & (2**62 - 1) for v in seeds], dtype=torch.long, device=device)
    return _mix(_mix(s & M32) ^ _mix((s >> 32) & M32))


def token_codes(vocab: int, device: torch.device | str = "cpu") -> Tensor:
    """int64 [V]: the per-token-id constants :func:`exp_noise` mixes in (kept as a buffer by a graph)."""
    return (torch.arange(vocab, dtype=torch.long, device=device) * _TOKEN) & M32


def exp_noise(keys: Tensor, t: Tensor | int, codes: Tensor) -> Tensor:
    """float32 [B, V]: the ``Exp(1)`` noise of token index ``t`` (an int, or a [B] or [1] tensor) of rows with
    ``keys`` [B], over the token ids whose :func:`token_codes` are ``codes`` [V]."""
    if keys.device.type == "cpu":  # the same integers through numpy: about half the time of small torch ops
        k, c = keys.numpy().astype(np.uint64), codes.numpy().astype(np.uint64)
        tt = np.asarray(t.numpy() if isinstance(t, Tensor) else int(t), dtype=np.uint64)
        r = _mix(k ^ ((tt * np.uint64(_GOLD)) & np.uint64(M32)))
        x = _mix(_mix(r[:, None] ^ c[None, :]))
        u = ((x >> np.uint64(9)).astype(np.float32) + np.float32(0.5)) * np.float32(1.0 / 2**23)
        return -torch.log(torch.from_numpy(u))
    spread = ((t * _GOLD) & M32) if isinstance(t, Tensor) else (int(t) * _GOLD) & M32  # an int stays on the host
    r = _mix(keys ^ spread)
    return -torch.log(_uniform(_mix(_mix(r[:, None] ^ codes[None, :]))))


def _uniform(x: Tensor) -> Tensor:
    """float32 in (0, 1) from 32-bit integers: the top 23 bits plus a half, so the largest value, 1 - 2**-24, is
    still below 1 in float32 (24 bits would round it to 1, an ``Exp`` draw of 0 and a race won by a token of
    probability 0)."""
    return ((x >> 9).float() + 0.5) * (1.0 / 2**23)


def race(probs: Tensor, noise: Tensor) -> Tensor:
    """[B] the token each row's exponential race picks: ``argmax(p / E)``, a draw from ``p``."""
    return (probs / noise).argmax(-1)


__all__ = ["exp_noise", "race", "row_keys", "token_codes"]
