"""Independent reference values for the tests: written from the formulas, not through robosteer's code, so a
test that compares against them fails when the code's arithmetic is wrong."""

from __future__ import annotations

import math
from fractions import Fraction


def mcnemar_by_hand(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p from the discordant counts, in exact rational arithmetic:
    min(1, 2 * P[Binomial(n, 1/2) <= min(only_a, only_b)])."""
    n, k = only_a + only_b, min(only_a, only_b)
    if n == 0:
        return 1.0
    tail = Fraction(sum(math.comb(n, i) for i in range(k + 1)), 2**n)
    return float(min(Fraction(1), 2 * tail))


def discordant(a: dict, b: dict) -> tuple[int, int]:
    """(successes of a only, successes of b only) over the keys both have; values are truthy outcomes."""
    keys = set(a) & set(b)
    return sum(1 for s in keys if a[s] and not b[s]), sum(1 for s in keys if b[s] and not a[s])


def wilson_by_hand(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval, (p + z^2/2n +- z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n)."""
    p = k / n
    c = (p + z * z / (2 * n)) / (1 + z * z / n)
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, c - h), min(1.0, c + h)


def icc1_by_hand(outcomes: list[list[float]]) -> float:
    """ICC(1) of balanced groups, from the one-way ANOVA mean squares written out with plain sums."""
    g, k = len(outcomes), len(outcomes[0])
    assert all(len(t) == k for t in outcomes), "balanced trials only"
    grand = sum(sum(t) for t in outcomes) / (g * k)
    means = [sum(t) / k for t in outcomes]
    msb = k * sum((m - grand) ** 2 for m in means) / (g - 1)
    msw = sum((x - m) ** 2 for t, m in zip(outcomes, means) for x in t) / (g * (k - 1))
    return (msb - msw) / (msb + (k - 1) * msw)


def max_abs_diff(a: dict, b: dict) -> float:
    """Largest absolute difference between two state dicts with the same keys."""
    assert set(a) == set(b)
    return max(float((a[k].double() - b[k].double()).abs().max()) for k in a)
