"""Evaluation on held-out seeds: success over valid and all episodes, Wilson CIs, progress, throughput."""

from __future__ import annotations

import json
import os
import platform
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from robosteer.envs.registry import get_task, split_of
from robosteer.envs.task import lockstep_batch
from robosteer.eval.stats import wilson
from robosteer.planners.base import Planner
from robosteer.rollout import RolloutConfig, RolloutStats, oracle_stages_for, rollout
from robosteer.rollout.episode import EpisodeResult
from robosteer.runs import environment


@dataclass
class EvalSpec:
    task: str
    planner: str
    seeds: list[int]
    split: str  # the split the seeds came from ("custom" for an explicit range)
    difficulty: str | None = None
    batch_size: int = 64  # episodes stepped in lock-step


def seeds_label(seeds: list[int]) -> str:
    if seeds and seeds == list(range(seeds[0], seeds[0] + len(seeds))):
        return f"{seeds[0]}-{seeds[-1]}"
    return ",".join(map(str, seeds))


def summarize(results: list[EpisodeResult]) -> dict[str, Any]:
    n = len(results)
    valid = [r for r in results if r.valid]
    k_valid = sum(r.success for r in valid)
    k_all = sum(r.success for r in results)
    invalid = Counter()
    for r in results:
        invalid.update(r.invalid_kinds)
    calls = [c for r in results for c in r.calls]
    return {
        "episodes": n,
        "valid_episodes": len(valid),
        "success_rate": k_valid / len(valid) if valid else 0.0,  # over valid episodes, as the memory-planner paper reports
        "success_ci95": list(wilson(k_valid, len(valid))),
        "success_rate_all": k_all / n if n else 0.0,
        "success_ci95_all": list(wilson(k_all, n)),
        "successes": k_all,
        "mean_progress": sum(r.progress for r in results) / n if n else 0.0,
        "status": dict(Counter(r.status for r in results)),
        "failure_reasons": dict(Counter(r.reason for r in results if not r.success)),
        "invalid_outputs": dict(invalid),
        "decisions": len(calls),
        "planner_decisions": sum(c.driver == "planner" for c in calls),
        "stage_funnel": stage_funnel(results),
    }


def stage_funnel(results: list[EpisodeResult]) -> list[dict[str, Any]]:
    """Per stage: episodes that reached it, that got past it, and why the others ended there.

    Where a multi-stage task is lost (e.g. the second pick of a Swap task) is the first diagnostic of a
    memory failure; success alone hides it.
    """
    last = {}
    for r in results:
        if r.calls:
            last[id(r)] = max(c.stage for c in r.calls)
    n_stages = 1 + max(last.values(), default=-1)
    out = []
    for s in range(n_stages):
        reached = [r for r in results if r.calls and last[id(r)] >= s]
        passed = [r for r in reached if r.success or last[id(r)] > s]
        ok = {id(r) for r in passed}
        ended = Counter(r.reason for r in reached if id(r) not in ok)
        drivers = Counter(c.driver for r in reached for c in r.calls if c.stage == s)
        out.append({"stage": s, "driver": drivers.most_common(1)[0][0] if drivers else "", "reached": len(reached),
                    "passed": len(passed), "pass_rate": len(passed) / len(reached) if reached else 0.0,
                    "ended_here": dict(ended)})
    return out


def evaluate(
    spec: EvalSpec,
    planner: Planner,
    cfg: RolloutConfig | None = None,
    progress: Callable[[int], None] | None = None,
) -> dict[str, Any]:
    cfg = cfg or RolloutConfig()
    task = get_task(spec.task)
    difficulty = task.check_difficulty(spec.difficulty)
    stats = RolloutStats()
    results: list[EpisodeResult] = []
    t0 = time.perf_counter()
    batch = lockstep_batch(task, spec.batch_size, cfg.procs)
    for lo in range(0, len(spec.seeds), batch):
        chunk = spec.seeds[lo : lo + batch]
        results += rollout(
            spec.task, chunk, planner, cfg, difficulty, stats=stats,
            on_done=(lambda r: progress(1)) if progress else None,
        )
    wall = time.perf_counter() - t0
    oracle_stages = oracle_stages_for(spec.task, cfg)
    out = {
        "task": spec.task,
        "suite": task.suite,
        "planner": spec.planner,
        "split": spec.split,
        "seeds": seeds_label(spec.seeds),
        "seed_splits": dict(Counter(split_of(s) for s in spec.seeds)),
        "difficulty": difficulty,
        "memory": cfg.memory.value,
        "oracle_stages": sorted(oracle_stages),
        "planner_stages": sorted(_verbs(spec.task, difficulty) - oracle_stages),
        **summarize(results),
        "env_steps": stats.env_steps,
        "planner_calls": stats.planner_calls,
        "wall_s": wall,
        "env_steps_per_s": stats.env_steps / wall if wall > 0 else 0.0,
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count(), "platform": platform.platform()},
        "provenance": environment(getattr(planner, "device", None)),
    }
    verbs = [st.verb for st in task.spec(spec.seeds[0], difficulty).stages] if spec.seeds else []
    for row in out["stage_funnel"]:
        row["verb"] = verbs[row["stage"]] if row["stage"] < len(verbs) else ""
    out["per_episode"] = [
        {"seed": r.seed, "success": r.success, "progress": r.progress, "status": r.status, "reason": r.reason,
         "valid": r.valid, "steps": r.steps}
        for r in results
    ]
    return out


def _verbs(task: str, difficulty: str) -> set[str]:
    """Stage verbs of the task (over a few seeds: a task's stages can depend on the seed) plus the subgoal verbs
    an expert uses on the way (``move`` before a push or a timed press)."""
    t = get_task(task)
    verbs = {s.verb for seed in range(8) for s in t.spec(seed, difficulty).stages}
    return verbs | ({"move"} if verbs & {"push"} else set())


def suite_summary(rows: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per suite (and ``all``): the mean of the tasks' success rates and the pooled rate with its Wilson CI,
    over all episodes (invalid ones count as failures)."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault(r["suite"], []).append(r)
    if len(groups) > 1:
        groups["all"] = list(rows)
    out = {}
    for name, rs in groups.items():
        k = sum(r["successes"] for r in rs)
        n = sum(r["episodes"] for r in rs)
        out[name] = {"tasks": len(rs), "mean_success": sum(r["success_rate_all"] for r in rs) / len(rs),
                     "pooled_success": k / n if n else 0.0, "pooled_ci95": list(wilson(k, n)), "episodes": n}
    return out


def write_json(path: str | os.PathLike, obj: Any) -> None:
    """Write atomically (temp file + rename) so a killed run never leaves half a file."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=False) + "\n")
    os.replace(tmp, p)
