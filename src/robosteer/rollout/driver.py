"""Lock-step driver: many episode generators, one batched planner call per round, one batched env step."""

from __future__ import annotations

import contextlib
import gc
from typing import Any, Callable, Iterator

from robosteer.planners.base import Planner, PlannerRequest
from robosteer.rollout.episode import EpisodeResult
from robosteer.rollout.group import EpisodeGroup, RolloutConfig, RolloutStats, answer_round
from robosteer.rollout.pool import process_rollout
from robosteer.rollout.ray_pool import ray_rollout
from robosteer.errors import RobosteerError


@contextlib.contextmanager
def collector_paused() -> Iterator[None]:
    """Python's cyclic garbage collector off while a rollout runs (on again after, where it was on). A rollout
    makes tens of thousands of objects that live until it ends (frames, requests, completions), and each full
    collection they set off walks every object of the process: on one GPU, 10-15% of a step. What they free is
    freed by reference counts; the cycles wait for the next collection."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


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

    ``sample_seeds`` (one per episode, when sampling): decision ``d`` of episode ``i`` samples with its own seed
    (``request_seed(sample_seeds[i], d)``), so an episode's outputs do not depend on which other episodes share
    its batch (batched equals sequential). The cyclic garbage collector is off while it runs.

    ``cfg.workers > 0`` runs the envs in that many Ray workers (:mod:`robosteer.rollout.ray_pool`) with the
    planner batched here, ``cfg.procs > 0`` in that many processes of this host (:mod:`robosteer.rollout.pool`):
    the same episodes, by test.
    """
    if sample_seeds is not None and len(sample_seeds) != len(seeds):
        raise ValueError(f"{len(sample_seeds)} sample seeds for {len(seeds)} episodes")
    with collector_paused():
        return _rollout(task, seeds, planner, cfg, difficulty, keep_frames, record_every, stats, on_done,
                        spec_transform, record, sample_seeds)


def _rollout(task, seeds, planner, cfg, difficulty, keep_frames, record_every, stats, on_done, spec_transform,
             record, sample_seeds) -> list[EpisodeResult]:
    if record is not None:
        record[:] = [[] for _ in seeds]
    cfg = cfg or RolloutConfig()
    stats = stats if stats is not None else RolloutStats()
    if cfg.workers > 0 and cfg.procs > 0:
        raise RobosteerError("give --ray-workers or --procs, not both")
    if cfg.procs > 0:
        return process_rollout(task, seeds, planner, cfg, difficulty, keep_frames, record_every, stats, on_done,
                               spec_transform, record, sample_seeds)
    if cfg.workers > 0:
        return ray_rollout(task, seeds, planner, cfg, difficulty, keep_frames, record_every, stats, on_done,
                           spec_transform, record, sample_seeds)
    group = EpisodeGroup(task, seeds, cfg, difficulty, keep_frames, record_every, spec_transform, planner.grounded)
    seed_of = None if sample_seeds is None else dict(enumerate(sample_seeds))
    while True:
        for _, res in group.take_finished():
            if on_done is not None:
                on_done(res)
        reqs = group.requests()
        if not reqs:
            break
        outs = answer_round(planner, reqs, cfg, stats, seed_of)
        if record is not None:
            for i, c in outs.items():
                record[i].append((reqs[i], c))
        group.answer(outs)
    for _, res in group.take_finished():
        if on_done is not None:
            on_done(res)
    steps, frames = group.close()
    stats.env_steps += steps
    stats.frames_rendered += frames
    return [r for r in group.results if r is not None]


__all__ = ["collector_paused", "rollout"]
