"""Lock-step driver: many episode generators, one batched planner call per round, one batched env step."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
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
    sample: bool = False  # greedy decode for evaluation
    temperature: float = 1.0


def make_vec_env(task: str, difficulty: str | None = None, **kw: Any) -> Any:
    """The subgoal-level env of ``task``: MemTable, or the ManiSkill3 scene for ``maniskill/<Task>``."""
    from robosteer.envs.memtable.tasks import get_task

    if get_task(task).simulator == "maniskill":
        from robosteer.envs.maniskill.vec_env import ManiSkillVecEnv

        return ManiSkillVecEnv(task, difficulty, **kw)
    return MemTableVecEnv(task, difficulty, **kw)


def oracle_stages_for(task: str, cfg: RolloutConfig) -> frozenset[str]:
    """The stage verbs the oracle drives in ``task``: the config's, else the task's default (the stages that
    need no memory; the planner drives the ones that do)."""
    from robosteer.envs.memtable.tasks import get_task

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


def rollout(
    task: str,
    seeds: list[int],
    planner: Planner,
    cfg: RolloutConfig | None = None,
    difficulty: str | None = None,
    keep_frames: bool = False,
    record_every: int | None = None,
    stats: RolloutStats | None = None,
    on_done: Callable[[EpisodeResult], None] | None = None,
    spec_transform: Callable[[Any], Any] | None = None,
    record: list[list[tuple[PlannerRequest, Any]]] | None = None,
    sample_seeds: list[int] | None = None,
) -> list[EpisodeResult]:
    """Run one episode per seed in lock-step; returns results in seed order.

    ``record``: if given, ``record[i]`` receives every ``(request, completion)`` of episode ``i`` in order (what
    the RL losses recompute log-probabilities on). ``stats.generate_s`` accumulates time inside the planner.

    ``sample_seeds`` (one per episode, when sampling): decision ``d`` of episode ``i`` samples from its own
    generator seeded by ``(sample_seeds[i], d)``, so an episode's outputs do not depend on which other episodes
    share its batch (batched equals sequential).
    """
    if sample_seeds is not None and len(sample_seeds) != len(seeds):
        raise ValueError(f"{len(sample_seeds)} sample seeds for {len(seeds)} episodes")
    if record is not None:
        record[:] = [[] for _ in seeds]
    cfg = cfg or RolloutConfig()
    stats = stats if stats is not None else RolloutStats()
    actor = None
    if cfg.actor:
        from robosteer.actors.openpi import RemoteActor

        actor = RemoteActor(cfg.actor)
    env = make_vec_env(task, difficulty, frame_subsample=cfg.frame_subsample, record_every=record_every,
                       spec_transform=spec_transform, actor=actor)
    env.reset(seeds)
    gens = []
    oracle_stages = oracle_stages_for(task, cfg)
    for i in range(len(seeds)):
        mem = MemoryState(cfg.memory, cfg.recent_frames, KeyframeBuffer(cfg.merge_distance, cfg.capacity))
        gens.append(run_episode(env, i, mem, planner.grounded, oracle_stages, keep_frames,
                                retry_invalid=cfg.sample))
    results: list[EpisodeResult | None] = [None] * len(seeds)
    pending: dict[int, Any] = {}

    def advance(i: int, value: Any) -> None:
        try:
            pending[i] = gens[i].send(value)
        except StopIteration as stop:
            pending.pop(i, None)
            results[i] = stop.value
            if on_done is not None:
                on_done(stop.value)

    for i in range(len(seeds)):
        advance(i, None)
    while pending:
        reqs = {i: p for i, p in pending.items() if isinstance(p, PlannerRequest)}
        if reqs:
            order = list(reqs)
            t_gen = time.perf_counter()
            kw = {}
            if cfg.sample and sample_seeds is not None:
                kw["seeds"] = [request_seed(sample_seeds[i], reqs[i].decision) for i in order]
            outs = planner.generate([reqs[i] for i in order], sample=cfg.sample, temperature=cfg.temperature, **kw)
            stats.generate_s += time.perf_counter() - t_gen
            if len(outs) != len(order):
                raise RuntimeError(f"planner {planner.name} returned {len(outs)} completions for {len(order)} requests")
            stats.planner_calls += 1
            stats.planner_requests += len(order)
            for i, c in zip(order, outs):
                if record is not None:
                    record[i].append((reqs[i], c))
                advance(i, c)
            continue  # answered episodes now want to act (or ask again)
        cmds = {i: p.subgoal for i, p in pending.items() if isinstance(p, SubgoalCommand)}
        new = env.step(cmds)
        for i, frames in new.items():
            advance(i, frames)
    stats.env_steps += env.env_steps
    stats.frames_rendered += env.frames_rendered
    if actor is not None:
        actor.close()
    return [r for r in results if r is not None]
