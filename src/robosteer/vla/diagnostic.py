"""The initial-state variance diagnostic, as pure functions of per-state outcomes.

"Lightweight Adaptation of Pretrained Robot Manipulation Systems", section 4.3.2: run the frozen policy on every
initial state of a task, several trials each, and ask how much of the reward's variance is the initial state's
doing. When per-state success spans 0-80%, a GRPO batch of a few rollouts on randomly drawn states has a success
rate that swings by tens of points by chance alone, and its advantages mostly say which states were drawn.

Inputs: ``outcomes``: state -> list of binary trial outcomes (True = success). Balanced trials (every state the
same count) are what the ANOVA estimator assumes; unbalanced input uses each state's own count.
"""

from __future__ import annotations

import math
from typing import Hashable

import numpy as np

from robosteer.eval.stats import wilson


def per_state(outcomes: dict[Hashable, list[bool]]) -> list[dict]:
    """One row per state, sorted by success rate (ascending, as the paper's figure 6 bars): state, successes,
    trials, rate and its Wilson 95% interval."""
    rows = []
    for s, trials in outcomes.items():
        k, n = int(sum(bool(t) for t in trials)), len(trials)
        rows.append({"state": s, "successes": k, "trials": n, "rate": k / n if n else 0.0, "ci95": list(wilson(k, n))})
    return sorted(rows, key=lambda r: (r["rate"], str(r["state"])))


def variance_split(outcomes: dict[Hashable, list[bool]]) -> dict[str, float]:
    """How much of the binary reward's variance the initial state explains.

    * ``explained``: ``Var_s(p_s) / (pbar (1 - pbar))``, the between-state variance of the per-state rates over
      the total variance of one reward (per-state rates carry trial noise, so this is biased upward);
    * ``icc``: the one-way ANOVA intraclass correlation ICC(1), ``(MSB - MSW) / (MSB + (k - 1) MSW)`` with ``k``
      the mean trials per state, which removes that bias (it can fall below 0 when states do not differ);
    * ``mean``: the pooled success rate ``pbar``.
    """
    groups = [np.asarray(t, dtype=float) for t in outcomes.values() if len(t)]
    allr = np.concatenate(groups)
    pbar = float(allr.mean())
    rates = np.array([g.mean() for g in groups])
    total = pbar * (1 - pbar)
    explained = float(np.mean((rates - pbar) ** 2) / total) if total > 0 else 0.0
    n_states, n = len(groups), len(allr)
    k = n / n_states
    ssb = sum(len(g) * (g.mean() - pbar) ** 2 for g in groups)
    ssw = sum(((g - g.mean()) ** 2).sum() for g in groups)
    msb = ssb / (n_states - 1) if n_states > 1 else 0.0
    msw = ssw / (n - n_states) if n > n_states else 0.0
    denom = msb + (k - 1) * msw
    icc = float((msb - msw) / denom) if denom > 0 else 0.0
    return {"mean": pbar, "explained": explained, "icc": icc, "states": n_states, "trials": n}


def batch_spread(rates: list[float], n_rollouts: int, draws: int = 20_000, seed: int = 0) -> dict[str, float]:
    """The success rate of one batch of ``n_rollouts`` episodes on initial states drawn uniformly at random
    (with replacement), each succeeding with its state's rate: what a policy that never changes would show
    from batch to batch. Returns its exact standard deviation, ``sqrt((mean p(1-p) + Var p) / N)`` (the
    trial noise plus the state draw), and from ``draws`` simulated batches their standard deviation, the 5th and
    95th percentiles and their distance (``range90``)."""
    p = np.asarray(rates, dtype=float)
    var = (np.mean(p * (1 - p)) + np.var(p)) / n_rollouts
    rng = np.random.default_rng(seed)
    states = rng.integers(0, len(p), size=(draws, n_rollouts))
    batch = (rng.random((draws, n_rollouts)) < p[states]).mean(1)
    lo, hi = np.quantile(batch, [0.05, 0.95])
    return {"std": math.sqrt(var), "simulated_std": float(batch.std()), "p05": float(lo), "p95": float(hi),
            "range90": float(hi - lo),
            "mean": float(p.mean()), "n_rollouts": int(n_rollouts)}


__all__ = ["batch_spread", "per_state", "variance_split"]
