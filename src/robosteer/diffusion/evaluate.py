"""Evaluating a frozen video planner under a sampler (``robosteer video eval``).

MemTable-Goal: each episode generates a video from its first frame (the task's instruction, the sampler, the
goal frame when the sampler uses one), turns it into grounded subgoals (:func:`robosteer.diffusion.act.memtable_plan`)
and runs them with the frozen grounded actor. ``replan``:

* ``none`` (the paper's No-Replan, NR): one video; when its plan is spent the episode ends;
* ``full``: a new video from the current frame whenever the plan is spent or the gripper stalls (moves less
  than ``STALL_EPS`` px for ``STALL_STEPS`` steps), at most ``MAX_REPLANS`` times (AVDC Full's rule).

Each episode's sampler noise is seeded by its (task, state) and its replan count, so two samplers evaluated on
the same states start from the same noise and pair episode by episode (``robosteer compare``). The JSON has the
fields ``robosteer eval`` writes: per task ``episodes``, ``successes``, ``success``, ``ci95`` and
``per_episode`` (``seed`` = the initial state), plus the plans' validity and replans.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any, Callable

import numpy as np

from robosteer.diffusion.act import memtable_plan
from robosteer.diffusion.goals import check_source, generated_goals, sim_goals
from robosteer.diffusion.sample import SamplerSpec, generate
from robosteer.errors import RobosteerError
from robosteer.eval.stats import wilson

STALL_STEPS, STALL_EPS, MAX_REPLANS = 15, 1e-3, 5
REPLANS = ("none", "full")

# videos(frames [n, S, S, 3], instructions, goals or None, seeds, idx) -> uint8 [n, F, S, S, 3]
VideoFn = Callable[[np.ndarray, list[str], "np.ndarray | None", list[int], np.ndarray], np.ndarray]


def model_videos(model: Any, spec: SamplerSpec) -> VideoFn:
    def fn(frames, instructions, goals, seeds, idx):
        return generate(model, instructions, frames, spec, seeds, goals=goals)

    return fn


def episode_seed(task: int, state: int, replan: int) -> int:
    return (int(task) * 1000 + int(state)) * 16 + int(replan)


def run_memtable(videos: VideoFn, tasks: list[int], states: list[int], size: int, goals: np.ndarray | None,
                 replan: str = "none", progress: Callable[[int], None] | None = None) -> list[dict[str, Any]]:
    """Episodes ``(tasks[i], states[i])`` driven by videos; one record per episode."""
    from robosteer.actors.grounded import GroundedActor
    from robosteer.envs.memtable.goal import GOAL_TASKS, GoalEnv

    if replan not in REPLANS:
        raise RobosteerError(f"unknown --replan {replan!r}: none or full")
    env = GoalEnv(tasks, states, size=size, resample="area")
    w = env.world
    n = env.n
    actor = GroundedActor()
    actor.reset(w)
    queue: list[list[Any]] = [[] for _ in range(n)]
    plans = np.zeros(n, np.int64)  # videos generated
    invalid = np.zeros(n, np.int64)
    first_valid = np.zeros(n, bool)
    reasons: list[list[str]] = [[] for _ in range(n)]
    given_up = np.zeros(n, bool)
    still = np.zeros(n, np.int64)
    instr = [GOAL_TASKS[t].instruction for t in tasks]
    budget = 1 if replan == "none" else 1 + MAX_REPLANS
    finished = 0
    while True:
        live = ~w.done & ~given_up
        if not live.any():
            break
        need = np.nonzero(live & actor.done & np.array([not q for q in queue]))[0]
        if len(need):
            can = need[plans[need] < budget]
            given_up[need[plans[need] >= budget]] = True
            if len(can):
                frames = env.observe(can)
                seeds = [episode_seed(tasks[i], states[i], plans[i]) for i in can]
                vids = videos(frames, [instr[i] for i in can], None if goals is None else goals[can], seeds, can)
                for k, i in enumerate(can):
                    plan = memtable_plan(w, int(i), vids[k])
                    reasons[i].append(plan.reason)
                    if plans[i] == 0:
                        first_valid[i] = plan.valid
                    plans[i] += 1
                    if plan.valid:
                        queue[i] = list(plan.subgoals)
                    else:
                        invalid[i] += 1
                        if plans[i] >= budget:
                            given_up[i] = True
        for i in np.nonzero(~w.done & ~given_up & actor.done)[0]:
            if queue[i]:
                actor.begin(w, int(i), queue[i].pop(0))
        live = ~w.done & ~given_up
        if not live.any():
            break
        before = w.gpos.copy()
        env.step(actor.act(w), active=live)
        moved = np.abs(w.gpos - before).max(1)
        still = np.where(live & ~actor.done & (moved < STALL_EPS) & ~w.busy, still + 1, 0)
        stalled = still >= STALL_STEPS
        if stalled.any() and replan == "full":
            actor.abort(stalled)
            for i in np.nonzero(stalled)[0]:
                queue[i] = []
            still[stalled] = 0
        done_now = int((w.done | given_up).sum())
        if progress is not None and done_now > finished:
            progress(done_now - finished)
            finished = done_now
    if progress is not None and n > finished:
        progress(n - finished)
    ok = env.success
    return [{"task": GOAL_TASKS[tasks[i]].name, "seed": int(states[i]), "success": bool(ok[i]),
             "first_plan_valid": bool(first_valid[i]), "videos": int(plans[i]), "invalid_plans": int(invalid[i]),
             "steps": int(w.t[i]), "plans": reasons[i]} for i in range(n)]


def summarise(records: list[dict[str, Any]], header: dict[str, Any]) -> dict[str, Any]:
    """The evaluation JSON: per task and overall success with Wilson intervals, validity, replans."""
    tasks = []
    for name in dict.fromkeys(r["task"] for r in records):
        rs = [r for r in records if r["task"] == name]
        k, n = sum(r["success"] for r in rs), len(rs)
        valid = sum(r["first_plan_valid"] for r in rs)
        tasks.append({"task": name, "episodes": n, "successes": k, "success": k / n, "ci95": list(wilson(k, n)),
                      "valid_episodes": valid, "invalid_episodes": n - valid,
                      "mean_videos": float(np.mean([r["videos"] for r in rs])),
                      "per_episode": [{"seed": r["seed"], "success": r["success"], "first_plan_valid":
                                       r["first_plan_valid"], "videos": r["videos"], "steps": r["steps"],
                                       "plans": r["plans"]} for r in rs]})
    k, n = sum(r["success"] for r in records), len(records)
    valid = sum(r["first_plan_valid"] for r in records)
    return {**header, "episodes": n, "successes": k, "success": k / n if n else 0.0, "ci95": list(wilson(k, n)),
            "valid_episodes": valid, "invalid_episodes": n - valid, "tasks": tasks}


def evaluate_video(model: Any, tasks: list[int], states: list[int], spec: SamplerSpec, goal: str = "none",
                   replan: str = "none", progress: bool = False) -> dict[str, Any]:
    """``model`` on MemTable-Goal episodes tasks x states under ``spec``; the summary of :func:`summarise`."""
    from robosteer.envs.memtable.goal import GOAL_TASKS
    from robosteer.envs.suites import get_suite

    goal = check_source(goal)
    if spec.needs_goal and goal == "none":
        raise RobosteerError(f"sampler {spec.label()} needs goal frames: pass --goal sim (or a generator)")
    if model.spec.env != "memtable":
        raise RobosteerError(f"this video model was trained on {model.spec.env}; evaluate it there (--env {model.spec.env})")
    suite = get_suite("memtable")
    ep_tasks = [t for t in tasks for _ in states]
    ep_states = [s for _ in tasks for s in states]
    for s in states:
        if not suite.is_eval_state(s):
            raise RobosteerError(f"state {s} is not an evaluation state (0..{suite.n_eval_states - 1})")
    for t in set(ep_tasks):
        if GOAL_TASKS[t].instruction not in model.spec.instructions:
            raise RobosteerError(f"the video model was not trained on task {GOAL_TASKS[t].name}; train it with "
                                 f"--tasks including it")
    size = model.spec.size
    t0 = time.time()
    goals = None
    if spec.needs_goal or goal != "none":
        if goal == "sim":
            goals = sim_goals(suite, ep_tasks, ep_states, size)
        elif goal != "none":
            env_frames = suite.make_env(ep_tasks, ep_states, frame_size=size).observe(np.arange(len(ep_tasks)))
            goals = generated_goals(goal, env_frames, [GOAL_TASKS[t].instruction for t in ep_tasks])
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(ep_tasks), desc=f"video eval {spec.label()}", unit="ep", leave=False)
    records = run_memtable(model_videos(model, spec), ep_tasks, ep_states, size, goals, replan,
                           progress=bar.update if bar is not None else None)
    if bar is not None:
        bar.close()
    header = {"planner": f"video:{spec.label()}" + ("" if replan == "none" else "+replan"), "env": "memtable",
              "sampler": asdict(spec), "goal": goal, "replan": replan, "seconds": time.time() - t0}
    return summarise(records, header)


def write_eval(res: dict[str, Any], path: str | Path) -> Path:
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(res, indent=1) + "\n")
    tmp.replace(path)
    return path


__all__ = ["MAX_REPLANS", "REPLANS", "STALL_STEPS", "episode_seed", "evaluate_video", "model_videos",
           "run_memtable", "summarise", "write_eval"]
