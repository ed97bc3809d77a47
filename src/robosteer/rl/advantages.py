"""Advantage estimators for episode-level rewards ("Memory-Augmented VLM Planners for Long-Horizon VLA Control via RL", section 3.3). Pure functions on tensors.

Every planner call of an episode shares the episode's advantage (streaming: one reward per episode), so these
work on one scalar per episode.
"""

from __future__ import annotations

import torch
from torch import Tensor


def grpo_advantages(rewards: Tensor, scale_std: bool = False, eps: float = 1e-6) -> Tensor:
    """Group-relative advantages ``A_k = r_k - mean(r)`` (optionally ``/ (std(r) + eps)``).

    rewards: [G, K] (G groups of K episodes that share a seed) -> [G, K]. ``std`` is the population std
    (``unbiased=False``), as in the GRPO reference implementation's per-group normalization.
    """
    _check(rewards)
    adv = rewards - rewards.mean(dim=1, keepdim=True)
    if scale_std:
        adv = adv / (rewards.std(dim=1, unbiased=False, keepdim=True) + eps)
    return adv


def rloo_advantages(rewards: Tensor) -> Tensor:
    """Leave-one-out baseline ``A_k = r_k - mean_{j != k} r_j``. rewards: [G, K], K >= 2 -> [G, K].

    Equal to ``K / (K - 1) * (r_k - mean(r))``.
    """
    _check(rewards)
    k = rewards.shape[1]
    if k < 2:
        raise ValueError(f"RLOO needs K >= 2 episodes per group, got {k}")
    others = (rewards.sum(dim=1, keepdim=True) - rewards) / (k - 1)
    return rewards - others


def stage_advantages(rewards: Tensor, reach: Tensor, call_group: Tensor, call_member: Tensor, call_stage: Tensor,
                     leave_one_out: bool = False, scale_std: bool = False, eps: float = 1e-6) -> Tensor:
    """Per-call advantages with a stage-level baseline (reward-to-go credit; cf. GiGPO's step-level groups).

    A call made at stage ``s`` is compared only with the group members that also reached stage ``s``:
    ``A = r_k - mean{r_j : reach_j >= s}`` (``leave_one_out``: the mean over ``j != k``; a member alone at its
    stage gets 0). The baseline depends only on which stage the call was made at, not on the call's own
    output, so the estimate stays unbiased; what it removes is the noise of earlier stages' outcomes: with
    the episode baseline a wrong second pick after a lucky first pick gets a positive advantage.
    At the first stage every member is present and this equals GRPO (RLOO with ``leave_one_out``).

    rewards: [G, K] episode rewards; reach: [G, K] the furthest stage each episode reached (``inf`` or the
    stage count when it succeeded); call_group, call_member, call_stage: [N] int per planner call -> [N].
    """
    _check(rewards)
    if reach.shape != rewards.shape:
        raise ValueError(f"reach {tuple(reach.shape)} and rewards {tuple(rewards.shape)} differ in shape")
    out = torch.zeros(call_stage.shape[0], dtype=rewards.dtype)
    for n, (g, k, s) in enumerate(zip(call_group.tolist(), call_member.tolist(), call_stage.tolist())):
        present = reach[g] >= s
        if leave_one_out:
            present = present.clone()
            present[k] = False
            if not bool(present.any()):
                continue
        peers = rewards[g][present]
        a = rewards[g, k] - peers.mean()
        if scale_std:
            a = a / (rewards[g][reach[g] >= s].std(unbiased=False) + eps)
        out[n] = a
    return out


def ppo_bandit_advantages(rewards: Tensor, values: Tensor) -> Tensor:
    """Contextual-bandit PPO: ``A = r - V(state).detach()`` (no bootstrapping). rewards, values: [N] -> [N]."""
    if rewards.shape != values.shape:
        raise ValueError(f"rewards {tuple(rewards.shape)} and values {tuple(values.shape)} differ in shape")
    return rewards - values.detach()


def zero_variance(rewards: Tensor, tol: float = 1e-8) -> Tensor:
    """[G, K] -> bool [G]: groups whose rewards are all equal (no learning signal; DAPO drops them)."""
    _check(rewards)
    return (rewards.max(dim=1).values - rewards.min(dim=1).values) <= tol


def _check(rewards: Tensor) -> None:
    if rewards.dim() != 2:
        raise ValueError(f"rewards must be [groups, K], got shape {tuple(rewards.shape)}")


__all__ = ["grpo_advantages", "ppo_bandit_advantages", "rloo_advantages", "stage_advantages", "zero_variance"]
