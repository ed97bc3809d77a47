"""Confidence intervals and paired tests."""

from __future__ import annotations

import math


def wilson(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion; (0, 1) when n == 0."""
    if n < 0 or successes < 0 or successes > n:
        raise ValueError(f"need 0 <= successes <= n, got {successes}/{n}")
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    lo = 0.0 if successes == 0 else max(0.0, centre - half)  # exact at the edges, not 1e-17
    hi = 1.0 if successes == n else min(1.0, centre + half)
    return lo, hi


def mean_std(values: list[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (0 for fewer than two values)."""
    if not values:
        return float("nan"), float("nan")
    m = sum(values) / len(values)
    if len(values) < 2:
        return m, 0.0
    return m, math.sqrt(sum((v - m) ** 2 for v in values) / (len(values) - 1))


def mcnemar_exact(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value from the discordant counts of a paired comparison (episodes that
    succeed under A only, under B only): twice the binomial(n, 1/2) tail at the smaller count, capped at 1.
    Summed in log space, so it holds for any n."""
    if only_a < 0 or only_b < 0:
        raise ValueError(f"need counts >= 0, got {only_a}, {only_b}")
    n, k = only_a + only_b, min(only_a, only_b)
    if n == 0:
        return 1.0
    logs = [math.lgamma(n + 1) - math.lgamma(i + 1) - math.lgamma(n - i + 1) - n * math.log(2) for i in range(k + 1)]
    top = max(logs)
    tail = math.exp(top) * sum(math.exp(x - top) for x in logs)
    return min(1.0, 2.0 * tail)


def paired(a: dict[int, bool], b: dict[int, bool]) -> dict[str, float | int]:
    """Compare two planners episode by episode on the seeds both were run on: ``a`` and ``b`` map seed to
    success. Returns the counts (both, only_a, only_b, neither), the success difference over those seeds and
    the exact McNemar p-value."""
    seeds = sorted(set(a) & set(b))
    oa = sum(1 for s in seeds if a[s] and not b[s])
    ob = sum(1 for s in seeds if b[s] and not a[s])
    both = sum(1 for s in seeds if a[s] and b[s])
    n = len(seeds)
    return {"n": n, "both": both, "only_a": oa, "only_b": ob, "neither": n - both - oa - ob,
            "difference": (oa - ob) / n if n else 0.0, "p_mcnemar": mcnemar_exact(oa, ob)}
