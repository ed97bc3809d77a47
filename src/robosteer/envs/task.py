"""The task base: a named, seeded episode initializer with difficulties (MemTable's tasks and the ManiSkill3
task adapters both derive from it; the registry is :mod:`robosteer.envs.registry`)."""

from __future__ import annotations

from typing import Any

from robosteer.errors import RobosteerError
from robosteer.registry import did_you_mean

DIFFICULTIES = ("easy", "medium", "hard")


class Task:
    """``spec(seed, difficulty)`` makes the episode of a seed (an ``EpisodeSpec``); subclasses implement
    :meth:`make_spec`."""

    name: str = ""
    suite: str = ""
    simulator: str = "memtable"
    difficulties: tuple[str, ...] = DIFFICULTIES
    default_difficulty: str = "medium"
    # stage verbs the oracle drives by default (they need no memory); the planner drives the rest
    oracle_stages: frozenset[str] = frozenset()
    # episodes one process steps in lock-step at most (0: no limit); a simulator that holds a scene per episode
    # bounds its memory with it
    max_lockstep: int = 0

    def check_difficulty(self, difficulty: str | None) -> str:
        d = difficulty or self.default_difficulty
        if d not in self.difficulties:
            raise RobosteerError(f"unknown difficulty {d!r} for {self.name}{did_you_mean(d, list(self.difficulties))}")
        return d

    def make_spec(self, seed: int, difficulty: str) -> Any:
        raise NotImplementedError(f"{type(self).__name__} must define make_spec()")

    def spec(self, seed: int, difficulty: str | None = None) -> Any:
        return self.make_spec(int(seed), self.check_difficulty(difficulty))


def lockstep_batch(task: Task, want: int, procs: int = 0) -> int:
    """Episodes to run in one lock-step batch: ``want``, at most the task's ``max_lockstep`` per process."""
    cap = task.max_lockstep * max(1, procs) if task.max_lockstep else want
    return max(1, min(want, cap))


class EpisodeBatch:
    """The done / success / step-count views of a batch of one-env-per-episode control-level episodes
    (``envs`` with ``steps``; ``_done`` and ``_success`` boolean arrays), in :class:`GoalEnv`'s shape."""

    envs: list[Any]
    _done: Any
    _success: Any

    @property
    def done(self) -> Any:
        return self._done.copy()

    @property
    def success(self) -> Any:
        return self._success.copy()

    @property
    def t(self) -> Any:
        import numpy as np

        return np.array([e.steps for e in self.envs], np.int64)


__all__ = ["DIFFICULTIES", "EpisodeBatch", "Task", "lockstep_batch"]
