"""The MemTable task base class and layout helpers (the registry is :mod:`robosteer.envs.registry`)."""

from __future__ import annotations

import numpy as np

from robosteer.envs.memtable.spec import EpisodeSpec
from robosteer.envs.registry import DIFFICULTIES
from robosteer.errors import RobosteerError
from robosteer.registry import did_you_mean


class MemTableTask:
    """A seeded episode initializer. Subclasses document Task / Randomizations / Success and implement
    :meth:`make_spec`; the vectorized world executes the spec."""

    name: str = ""
    suite: str = ""
    simulator: str = "memtable"  # "maniskill": the same specs realized in ManiSkill3 (envs/maniskill)
    difficulties: tuple[str, ...] = DIFFICULTIES
    default_difficulty: str = "medium"
    # stage verbs the oracle drives by default (they need no memory); the planner drives the rest
    oracle_stages: frozenset[str] = frozenset({"press", "place"})

    def check_difficulty(self, difficulty: str | None) -> str:
        d = difficulty or self.default_difficulty
        if d not in self.difficulties:
            raise RobosteerError(f"unknown difficulty {d!r} for {self.name}{did_you_mean(d, list(self.difficulties))}")
        return d

    def make_spec(self, seed: int, difficulty: str) -> EpisodeSpec:
        raise NotImplementedError

    def spec(self, seed: int, difficulty: str | None = None) -> EpisodeSpec:
        return self.make_spec(int(seed), self.check_difficulty(difficulty))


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
