"""Policy-gradient losses on per-token log-probabilities ("Memory-Augmented VLM Planners for Long-Horizon VLA Control via RL", section 3.3; DAPO; Dr.GRPO).

Shapes: N sequences (one per planner call), T tokens. ``mask`` [N, T] is 1 on completion tokens, 0 on padding.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass
class LossStats:
    clip_fraction: float  # fraction of live tokens whose ratio was clipped on the active side
    ratio_mean: float
    kl: float  # mean k3 KL per live token (0 when no reference)
    tokens: int


def clipped_pg_loss(
    logp: Tensor,
    old_logp: Tensor,
    advantages: Tensor,
    mask: Tensor,
    eps_low: float = 0.2,
    eps_high: float = 0.28,
    norm_tokens: float | None = None,
) -> tuple[Tensor, LossStats]:
    """PPO-style clipped surrogate with asymmetric clip (DAPO): ratio in ``[1 - eps_low, 1 + eps_high]``.

    logp, old_logp, mask: [N, T]; advantages: [N] (one per sequence; broadcast over its tokens).
    Returns the loss to *minimize*: ``-sum(min(r A, clip(r) A) * mask) / norm_tokens``.

    ``norm_tokens``: Dr.GRPO constant normalization: divide by a constant (e.g. ``N_episodes * max_len``)
    rather than each sequence's own length, which removes the length bias. ``None`` divides by the number of
    live tokens (DAPO's token-level mean).
    """
    if logp.shape != old_logp.shape or logp.shape != mask.shape:
        raise ValueError(f"logp {tuple(logp.shape)}, old_logp {tuple(old_logp.shape)}, mask {tuple(mask.shape)}")
    if advantages.shape != logp.shape[:1]:
        raise ValueError(f"advantages must be [N]={logp.shape[0]}, got {tuple(advantages.shape)}")
    mask = mask.to(logp.dtype)
    ratio = torch.exp(logp - old_logp.detach())
    adv = advantages.detach()[:, None]
    unclipped = ratio * adv
    clipped = ratio.clamp(1 - eps_low, 1 + eps_high) * adv
    surrogate = torch.minimum(unclipped, clipped)
    denom = float(norm_tokens) if norm_tokens is not None else mask.sum().clamp(min=1.0)
    loss = -(surrogate * mask).sum() / denom
    with torch.no_grad():
        live = mask.sum().clamp(min=1.0)
        was_clipped = ((unclipped != clipped) & (clipped < unclipped)).to(mask.dtype)
        stats = LossStats(float((was_clipped * mask).sum() / live), float((ratio * mask).sum() / live), 0.0,
                          int(mask.sum()))
    return loss, stats


def kl_k3(logp: Tensor, ref_logp: Tensor, mask: Tensor, norm_tokens: float | None = None) -> Tensor:
    """k3 estimator of KL(pi || pi_ref) per token, ``exp(d) - d - 1`` with ``d = ref_logp - logp``; >= 0.

    logp, ref_logp, mask: [N, T] -> scalar (masked sum / norm_tokens, or / live tokens).
    """
    d = ref_logp.detach() - logp
    k3 = torch.exp(d) - d - 1.0
    mask = mask.to(logp.dtype)
    denom = float(norm_tokens) if norm_tokens is not None else mask.sum().clamp(min=1.0)
    return (k3 * mask).sum() / denom


def token_entropy(logits: Tensor, mask: Tensor) -> Tensor:
    """Mean entropy (nats) of the next-token distributions at live positions. logits [N, T, V] -> scalar."""
    logp = torch.log_softmax(logits.float(), dim=-1)
    ent = -(logp.exp() * logp).sum(-1)
    mask = mask.to(ent.dtype)
    return (ent * mask).sum() / mask.sum().clamp(min=1.0)


def value_loss(values: Tensor, returns: Tensor) -> Tensor:
    """Squared error of the scalar value head. values, returns: [N] -> scalar (mean)."""
    return ((values - returns.detach()) ** 2).mean()


__all__ = ["LossStats", "clipped_pg_loss", "kl_k3", "token_entropy", "value_loss"]
