"""Episodes advanced in lock-step on one env (:class:`EpisodeGroup`), the rollout settings, and one batched
planner call over every pending request (:func:`answer_round`). The local driver (:mod:`.driver`) and the Ray
workers (:mod:`.ray_pool`) are both built from these."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Callable

from robosteer.envs.memtable.env import MemTableVecEnv
from robosteer.memory.keyframes import KeyframeBuffer
from robosteer.memory.window import MemoryMode, MemoryState
from robosteer.planners.base import Planner, PlannerRequest
from robosteer.rollout.episode import EpisodeResult, SubgoalCommand, run_episode


@dataclass
class RolloutConfig:
    memory: MemoryMode = MemoryMode.standard  # buffer ablation
    recent_frames: int = 8  # FIFO window length (subsampled frames)
    frame_subsample: int = 5  # env steps per subsampled frame
    merge_distance: int = 8  # keyframe clustering gap, subsampled frames
    capacity: int = 8  # keyframes kept
    oracle_stages: frozenset[str] | None = None  # stage verbs the oracle drives; None: the task's default
    actor: str = ""  # "" (the in-process grounded actor) or an actor server's URL, e.g. ws://127.0.0.1:8000
    workers: int = 0  # 0: envs in this process; N: in N Ray workers (ROBOSTEER_RAY_ADDRESS names a cluster)
    procs: int = 0  # 0: envs in this process; N: in N worker processes of this host (rollout/pool.py)
    frame_size: int | None = None  # worker processes pool every frame they send to this size (None: as the
    # planner reads them; kept frames full size)
    cohorts: int = 0  # env workers in this many halves taking turns with the planner (0: 2 with a CUDA planner)
    sample: bool = False  # greedy decode for evaluation
    temperature: float = 1.0


def make_vec_env(task: str, difficulty: str | None = None, **kw: Any) -> Any:
    """The subgoal-level env of ``task``: MemTable, or a ManiSkill3 task adapter's (``maniskill/<Task>``, a
    user's ``module:Class``)."""
    from robosteer.envs.registry import get_task

    if get_task(task).simulator == "maniskill":
        from robosteer.envs.maniskill.vec_env import AdapterVecEnv

        return AdapterVecEnv(task, difficulty, **kw)
    return MemTableVecEnv(task, difficulty, **kw)


def oracle_stages_for(task: str, cfg: RolloutConfig) -> frozenset[str]:
    """The stage verbs the oracle drives in ``task``: the config's, else the task's default (the stages that
    need no memory; the planner drives the ones that do)."""
    from robosteer.envs.registry import get_task

    return cfg.oracle_stages if cfg.oracle_stages is not None else get_task(task).oracle_stages


@dataclass
class RolloutStats:
    planner_calls: int = 0  # batched generate() calls
    planner_requests: int = 0  # requests answered
    env_steps: int = 0
    frames_rendered: int = 0
    generate_s: float = 0.0  # wall time inside planner.generate


def request_seed(episode_seed: int, decision: int) -> int:
    """The sampling seed of one planner call: a fixed mix of the episode's sample seed and the call index."""
    import numpy as np

    return int(np.random.default_rng([int(episode_seed) & 0xFFFFFFFF, int(decision)]).integers(2**62))


class EpisodeGroup:
    """Episodes of one task on one env, advanced in lock-step: the part of a rollout that lives wherever the
    env does (in this process, or in a Ray worker: :mod:`robosteer.rollout.ray_pool`).

    ``requests()`` steps every episode that wants to act until each pending episode waits for the planner (or
    is done) and returns those requests; ``answer()`` hands back completions. An episode that reaches the
    planner early waits for the others' subgoals to finish, so each round asks the planner about every episode
    at once (a few large batches rather than a long tail of small ones). Episodes are independent and a
    sampled call's seed is a function of its episode and decision only, so when a request is answered changes
    no episode.
    """

    def __init__(self, task: str, seeds: list[int], cfg: RolloutConfig, difficulty: str | None = None,
                 keep_frames: bool = False, record_every: int | None = None,
                 spec_transform: Callable[[Any], Any] | None = None, grounded: bool = True):
        self.cfg = cfg
        self.actor = None
        if cfg.actor:
            from robosteer.actors.openpi import RemoteActor

            self.actor = RemoteActor(cfg.actor)
        self.env = make_vec_env(task, difficulty, frame_subsample=cfg.frame_subsample, record_every=record_every,
                                spec_transform=spec_transform, actor=self.actor)
        self.env.reset(seeds)
        oracle_stages = oracle_stages_for(task, cfg)
        self.gens = []
        for i in range(len(seeds)):
            mem = MemoryState(cfg.memory, cfg.recent_frames, KeyframeBuffer(cfg.merge_distance, cfg.capacity))
            self.gens.append(run_episode(self.env, i, mem, grounded, oracle_stages, keep_frames,
                                         retry_invalid=cfg.sample))
        self.results: list[EpisodeResult | None] = [None] * len(seeds)
        self.pending: dict[int, Any] = {}
        self.finished: list[int] = []  # episodes done since the last call to take_finished()
        for i in range(len(seeds)):
            self._advance(i, None)

    def _advance(self, i: int, value: Any) -> None:
        try:
            self.pending[i] = self.gens[i].send(value)
        except StopIteration as stop:
            self.pending.pop(i, None)
            self.results[i] = stop.value
            self.finished.append(i)

    def requests(self) -> dict[int, PlannerRequest]:
        """Pending planner requests (episode index -> request); empty when every episode is done."""
        while True:
            cmds = {i: p.subgoal for i, p in self.pending.items() if isinstance(p, SubgoalCommand)}
            if not cmds:
                return {i: p for i, p in self.pending.items() if isinstance(p, PlannerRequest)}
            new = self.env.step(cmds)
            for i, frames in new.items():
                self._advance(i, frames)

    def answer(self, completions: dict[int, Any]) -> None:
        for i, c in completions.items():
            self._advance(i, c)

    def take_finished(self) -> list[tuple[int, EpisodeResult]]:
        out = [(i, self.results[i]) for i in self.finished]
        self.finished = []
        return out

    def close(self) -> tuple[int, int]:
        """(env steps, frames rendered); closes a remote actor's connection."""
        if self.actor is not None:
            self.actor.close()
        return self.env.env_steps, self.env.frames_rendered


def answer_round(planner: Planner, reqs: dict[Any, PlannerRequest], cfg: RolloutConfig, stats: RolloutStats,
                 sample_seeds: dict[Any, int] | None) -> dict[Any, Any]:
    """One batched ``generate`` over every pending request (of any number of episode groups)."""
    order = list(reqs)
    kw = {}
    if cfg.sample and sample_seeds is not None:
        kw["seeds"] = [request_seed(sample_seeds[i], reqs[i].decision) for i in order]
    t_gen = time.perf_counter()
    outs = planner.generate([reqs[i] for i in order], sample=cfg.sample, temperature=cfg.temperature, **kw)
    stats.generate_s += time.perf_counter() - t_gen
    if len(outs) != len(order):
        raise RuntimeError(f"planner {planner.name} returned {len(outs)} completions for {len(order)} requests")
    stats.planner_calls += 1
    stats.planner_requests += len(order)
    return dict(zip(order, outs))


__all__ = ["EpisodeGroup", "RolloutConfig", "RolloutStats", "answer_round", "make_vec_env", "oracle_stages_for",
           "request_seed"]
