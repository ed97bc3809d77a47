"""Task base class, the task registry and the fixed seed splits."""

from __future__ import annotations

import re

import numpy as np

from robosteer.envs.memtable.spec import EpisodeSpec
from robosteer.errors import RobosteerError
from robosteer.registry import Registry, did_you_mean

TASKS: Registry[type["MemTableTask"]] = Registry("task")
SUITES = ("counting", "permanence", "referential", "imitation")
DIFFICULTIES = ("easy", "medium", "hard")

# Disjoint, fixed seed ranges [lo, hi). The test range starts at the seed's held-out seed 20260601.
SPLITS: dict[str, tuple[int, int]] = {
    "train": (0, 10_000_000),
    "val": (10_000_000, 10_100_000),
    "test": (20_260_601, 20_360_601),
}


def register_task(name: str, suite: str):
    if suite not in SUITES:
        raise ValueError(f"suite {suite!r} not in {SUITES}")

    def deco(cls: type["MemTableTask"]) -> type["MemTableTask"]:
        cls.name, cls.suite = name, suite
        return TASKS.register(name)(cls)

    return deco


def get_task(name: str) -> "MemTableTask":
    return TASKS.get(name)()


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


def resolve_tasks(name: str) -> list[str]:
    """``suite:all`` / ``suite:<suite>`` -> that suite's task names (suite order, then registration order);
    ``A,B`` -> those tasks; a task name -> ``[name]``. Unknown names get one clear error."""
    if "," in name:
        out = [t for part in name.split(",") if part.strip() for t in resolve_tasks(part.strip())]
        return list(dict.fromkeys(out))
    if not name.startswith("suite:"):
        get_task(name)
        return [name]
    suite = name[len("suite:"):]
    if suite != "all" and suite not in SUITES:
        raise RobosteerError(f"unknown suite {suite!r}{did_you_mean(suite, ['all', *SUITES])}")
    names = list(TASKS.names()) if hasattr(TASKS, "names") else list(TASKS)
    return [n for s in SUITES for n in names
            if get_task(n).suite == s and suite in ("all", s) and get_task(n).simulator == "memtable"]


def split_of(seed: int) -> str:
    for name, (lo, hi) in SPLITS.items():
        if lo <= seed < hi:
            return name
    return "none"


def split_seeds(split: str, n: int) -> list[int]:
    if split not in SPLITS:
        raise RobosteerError(f"unknown split {split!r}{did_you_mean(split, list(SPLITS))}")
    lo, hi = SPLITS[split]
    if n < 1 or n > hi - lo:
        raise RobosteerError(f"--episodes must be in 1..{hi - lo} for split {split!r}, got {n}")
    return list(range(lo, lo + n))


def parse_seed_range(text: str) -> list[int]:
    """``"A-B"`` (inclusive) or ``"A"`` -> seeds; one clear error otherwise."""
    m = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", text or "")
    if m is None:
        raise RobosteerError(f"bad seed range {text!r}: expected A-B with 0 <= A <= B, e.g. 20260601-20260800")
    a = int(m[1])
    b = int(m[2]) if m[2] is not None else a
    if b < a:
        raise RobosteerError(f"bad seed range {text!r}: end {b} is below start {a}")
    if b - a + 1 > 1_000_000:
        raise RobosteerError(f"seed range {text!r} has {b - a + 1} seeds; at most 1,000,000")
    return list(range(a, b + 1))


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
