"""The MemTable task base class and layout helpers (the registry is :mod:`robosteer.envs.registry`)."""

from __future__ import annotations

import numpy as np

from robosteer.envs.memtable.spec import EpisodeSpec
from robosteer.envs.task import Task


class MemTableTask(Task):
    """A seeded episode initializer. Subclasses document Task / Randomizations / Success and implement
    :meth:`make_spec`; the vectorized world executes the spec."""

    simulator: str = "memtable"  # "maniskill": the same specs realized in ManiSkill3 (envs/maniskill)
    oracle_stages: frozenset[str] = frozenset({"press", "place"})

    def make_spec(self, seed: int, difficulty: str) -> EpisodeSpec:
        raise NotImplementedError


def spaced_points(
    rng: np.random.Generator, n: int, y: tuple[float, float], x: tuple[float, float], min_dist: float
) -> list[tuple[float, float]]:
    """``n`` integer points in the box, pairwise at least ``min_dist`` apart (rejection sampling)."""
    for _ in range(1000):
        pts: list[tuple[float, float]] = []
        for _ in range(200):
            p = (float(rng.integers(y[0], y[1] + 1)), float(rng.integers(x[0], x[1] + 1)))
            if all((p[0] - q[0]) ** 2 + (p[1] - q[1]) ** 2 >= min_dist**2 for q in pts):
                pts.append(p)
                if len(pts) == n:
                    return pts
    raise RuntimeError(f"could not place {n} points {min_dist}px apart")
