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

import time
import zlib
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
MW_CHUNK = 25  # MetaWorld episodes run side by side (about 150 MB of renderer each)
STALL_MOVE_M = 1e-3  # MetaWorld: a hand moving less than this per step is still (AVDC's rule)
REPLANS = ("none", "full")

# videos(frames [n, S, S, 3], instructions, goals or None, seeds, idx) -> uint8 [n, F, S, S, 3]
VideoFn = Callable[[np.ndarray, list[str], "np.ndarray | None", list[int], np.ndarray], np.ndarray]


def model_videos(model: Any, spec: SamplerSpec) -> VideoFn:
    def fn(frames, instructions, goals, seeds, idx):
        return generate(model, instructions, frames, spec, seeds, goals=goals)

    return fn


def goal_videos(frames_per_video: int) -> VideoFn:
    """No video model: every "video" is the goal frame held still, so the plan is what the goal frame alone
    shows (the reference a goal-conditioned sampler can at most reach through the endpoint)."""

    def fn(frames, instructions, goals, seeds, idx):
        return np.repeat(np.asarray(goals)[:, None], frames_per_video, axis=1)

    return fn


def episode_seed(task: int, state: int, replan: int, trial: int = 0) -> int:
    """The sampler seed of an episode's ``replan``-th video: the same for every sampler, so they pair."""
    return ((int(task) * 10_000_000 + int(state)) * 64 + int(trial)) * 8 + int(replan)


class _Finished:
    """Reports episodes as they end to a ``progress(n)`` callback (a progress bar's ``update``)."""

    def __init__(self, progress: Callable[[int], None] | None, n: int):
        self.progress, self.n, self.seen = progress, n, 0

    def update(self, done: int) -> None:
        if self.progress is not None and done > self.seen:
            self.progress(done - self.seen)
            self.seen = done

    def finish(self) -> None:
        self.update(self.n)


def run_memtable(videos: VideoFn, tasks: list[int], states: list[int], size: int, goals: np.ndarray | None,
                 replan: str = "none", progress: Callable[[int], None] | None = None,
                 trials: list[int] | None = None, record: "set[int] | None" = None,
                 chains: "list[Any] | None" = None) -> list[dict[str, Any]]:
    """Episodes ``(tasks[i], states[i])`` driven by videos; one record per episode. ``trials[i]`` (default 0)
    seeds the sampler apart for repeated trials of one state; the actor and the world do not depend on it.
    Episodes in ``record`` also keep their executed frames (every control step) and generated videos
    (``frames``, ``generated``: uint8 arrays).

    ``chains`` (:func:`robosteer.envs.memtable.goal.chain`) runs chains of tasks instead (``tasks`` and
    ``states`` are then ignored): each task of a chain gets its own instruction, videos and step budget (the
    task's own), the chain stops at the first task not done in its budget, and ``goals`` may hold one goal per
    task (``[N, L, S, S, 3]``). Records then carry ``completed`` (tasks done in a row)."""
    from robosteer.actors.grounded import GroundedActor
    from robosteer.envs.memtable.goal import GOAL_TASKS, GoalEnv

    if replan not in REPLANS:
        raise RobosteerError(f"unknown --replan {replan!r}: none or full")
    if chains is not None:
        env = GoalEnv([], [], size=size, resample="area", chains=chains)
        tasks, states = [c.tasks[0] for c in chains], [c.index for c in chains]
    else:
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
    trials = [0] * n if trials is None else list(trials)
    record = set() if record is None else set(record)
    kept_frames: dict[int, list[np.ndarray]] = {i: [] for i in record}
    kept_videos: dict[int, list[np.ndarray]] = {i: [] for i in record}
    budget = 1 if replan == "none" else 1 + MAX_REPLANS
    ended = _Finished(progress, n)
    sub = np.zeros(n, np.int64)  # the task of its chain an episode is on
    sub_t0 = np.zeros(n, np.int64)
    sub_plans = np.zeros(n, np.int64)
    while True:
        if chains is not None:
            for i in np.nonzero(~w.done & ~given_up)[0]:
                k = int(np.searchsorted(chains[i].stage_end, w.stage[i], side="right"))
                if k != sub[i]:
                    sub[i], sub_t0[i], sub_plans[i], queue[i] = k, w.t[i], 0, []
                    instr[i] = GOAL_TASKS[chains[i].tasks[k]].instruction
                if w.t[i] - sub_t0[i] > GOAL_TASKS[chains[i].tasks[sub[i]]].max_steps:
                    given_up[i] = True  # this task's budget is spent: the chain ends here
        live = ~w.done & ~given_up
        if not live.any():
            break
        need = np.nonzero(live & actor.done & np.array([not q for q in queue]))[0]
        if len(need):
            can = need[sub_plans[need] < budget]
            given_up[need[sub_plans[need] >= budget]] = True
            if len(can):
                frames = env.observe(can)
                if chains is None:
                    seeds = [episode_seed(tasks[i], states[i], plans[i], trials[i]) for i in can]
                    g = None if goals is None else goals[can]
                else:
                    seeds = [episode_seed(chains[i].tasks[sub[i]], 1_000_000 + 8 * states[i] + sub[i], sub_plans[i],
                                          trials[i]) for i in can]
                    g = None if goals is None else goals[can, sub[can]]
                vids = videos(frames, [instr[i] for i in can], g, seeds, can)
                for k, i in enumerate(can):
                    if int(i) in record:
                        kept_videos[int(i)].append(vids[k])
                    plan = memtable_plan(w, int(i), vids[k])
                    reasons[i].append(plan.reason)
                    if plans[i] == 0:
                        first_valid[i] = plan.valid
                    plans[i] += 1
                    sub_plans[i] += 1
                    if plan.valid:
                        queue[i] = list(plan.subgoals)
                    else:
                        invalid[i] += 1
                        if sub_plans[i] >= budget:
                            given_up[i] = True
        for i in np.nonzero(~w.done & ~given_up & actor.done)[0]:
            if queue[i]:
                actor.begin(w, int(i), queue[i].pop(0))
        live = ~w.done & ~given_up
        if not live.any():
            break
        if record:
            rec_now = [i for i in record if live[i]]
            if rec_now:
                for i, f in zip(rec_now, env.observe(rec_now)):
                    kept_frames[i].append(f)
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
        ended.update(int((w.done | given_up).sum()))
    ended.finish()
    ok = env.success
    out = [{"task": GOAL_TASKS[tasks[i]].name, "seed": f"{int(states[i])}/{int(trials[i])}", "success": bool(ok[i]),
            "first_plan_valid": bool(first_valid[i]), "videos": int(plans[i]), "invalid_plans": int(invalid[i]),
            "steps": int(w.t[i]), "plans": reasons[i]} for i in range(n)]
    if chains is not None:
        for i, c in enumerate(chains):
            done = int(np.searchsorted(c.stage_end, w.stage[i], side="right"))
            out[i].update(task="chain", seed=f"{c.index}/{int(trials[i])}", completed=done, length=len(c.tasks),
                          chain=[GOAL_TASKS[t].name for t in c.tasks], success=done == len(c.tasks))
    for i in record:
        out[i]["frames"] = np.stack(kept_frames[i] + [env.observe([i])[0]])
        out[i]["generated"] = np.stack(kept_videos[i]) if kept_videos[i] else np.zeros((0,), np.uint8)
    return out


def expert_videos(frames_per_video: int) -> VideoFn:
    """MetaWorld, no video model: the scripted expert's own video from the episode's current state (run ahead
    on the live env and put back: :meth:`robosteer.envs.metaworld.MetaWorldEnv.expert_lookahead`),
    ``frames_per_video`` frames evenly spaced to its end. The ceiling a video model can reach through this
    video-to-action, for No-Replan and Full alike."""

    def fn(frames, instructions, goals, seeds, idx, batch=None):
        out = []
        for i in idx:
            _ok, fr = batch.envs[int(i)].expert_lookahead(frames=frames_per_video + 1)
            out.append(fr[1:])
        return np.stack(out)

    fn.needs_batch = True  # type: ignore[attr-defined]
    return fn


def run_metaworld(videos: VideoFn, tasks: list[str], seeds: list[int], camera: str, size: int,
                  goals: np.ndarray | None, replan: str = "none", max_steps: int = 500,
                  progress: Callable[[int], None] | None = None, trial: int = 0) -> list[dict[str, Any]]:
    """MetaWorld episodes ``(tasks[i], seeds[i])`` seen from ``camera``, driven by videos through AVDC's
    video-to-action (:mod:`robosteer.diffusion.mw_act`): one record per episode. ``replan``: ``none`` plans once;
    ``full`` plans again from the current frame when the arm has not moved (less than 1 mm a step) for
    ``STALL_STEPS`` steps, at most ``MAX_REPLANS`` times. An episode whose arm stalls with no replan left, or
    whose video gives no plan then, ends there (standing still it cannot succeed)."""
    from robosteer.diffusion.mw_act import WaypointController, plan_from_video
    from robosteer.envs.metaworld import CAMERAS, MetaWorldBatch, instruction

    if replan not in REPLANS:
        raise RobosteerError(f"unknown --replan {replan!r}: none or full")
    env = MetaWorldBatch(tasks, seeds, camera=camera, image_size=size, max_steps=max_steps, lazy_frames=True)
    n = env.n
    try:
        ctl: list[Any] = [None] * n
        plans = np.zeros(n, np.int64)
        invalid = np.zeros(n, np.int64)
        first_valid = np.zeros(n, bool)
        reasons: list[list[str]] = [[] for _ in range(n)]
        given_up = np.zeros(n, bool)
        still = np.zeros(n, np.int64)
        budget = 1 if replan == "none" else 1 + MAX_REPLANS
        instr = [instruction(t) for t in tasks]
        cam_id = CAMERAS.index(camera)
        ended = _Finished(progress, n)
        last = np.stack([st[:3] for st in env.states(range(n))])
        while True:
            live = ~env.done & ~given_up
            need = np.nonzero(live & np.array([c is None for c in ctl]))[0]
            if len(need):
                given_up[need[plans[need] >= budget]] = True
                can = need[plans[need] < budget]
                if len(can):
                    frames = env.observe(can)
                    sd = [episode_seed(zlib.crc32(tasks[i].encode()) % 1000 * 3 + cam_id, seeds[i], plans[i], trial)
                          for i in can]
                    kw = {"batch": env} if getattr(videos, "needs_batch", False) else {}
                    vids = videos(frames, [instr[i] for i in can], None if goals is None else goals[can], sd, can, **kw)
                    for k, i in enumerate(can):
                        video = np.concatenate([frames[k][None], vids[k]])
                        plan = plan_from_video(env.envs[i], video, np.random.default_rng(sd[k]))
                        reasons[i].append(plan.reason)
                        if plans[i] == 0:
                            first_valid[i] = plan.valid
                        plans[i] += 1
                        if plan.valid:
                            ctl[i] = WaypointController(plan)
                        else:
                            invalid[i] += 1
                            given_up[i] = True
                        still[i] = 0
            live = ~env.done & ~given_up
            if not live.any():
                break
            actions = np.zeros((n, 4))
            states = env.states(range(n))
            for i in np.nonzero(live)[0]:
                actions[i] = ctl[i].act(states[i][:3])
            env.step(np.where(live[:, None], actions, 0.0))
            hand = np.stack([st[:3] for st in env.states(range(n))])
            moved = np.linalg.norm(hand - last, axis=1)
            last = hand
            still = np.where(live & (moved < STALL_MOVE_M), still + 1, 0)
            for i in np.nonzero(live & (still >= STALL_STEPS) & ~env.done)[0]:
                ctl[i] = None  # replan (full) or give up (none, or the replans are spent)
                if plans[i] >= budget:
                    given_up[i] = True
            ended.update(int((env.done | given_up).sum()))
        ended.finish()
        ok = env.success
        t = env.t
        return [{"task": tasks[i], "camera": camera, "seed": f"{int(seeds[i])}/{camera}", "success": bool(ok[i]),
                 "first_plan_valid": bool(first_valid[i]), "videos": int(plans[i]), "invalid_plans": int(invalid[i]),
                 "steps": int(t[i]), "plans": reasons[i]} for i in range(n)]
    finally:
        env.close()


def evaluate_video_metaworld(model: Any, tasks: list[str], seeds: list[int], spec: SamplerSpec,
                             cameras: tuple[str, ...] = ("corner", "corner2", "corner3"), goal: str = "none",
                             replan: str = "none", max_steps: int = 500, progress: bool = False,
                             expert_video: bool = False, selection: bool = False) -> dict[str, Any]:
    """``model`` on MetaWorld: tasks x cameras x seeds (the paper's grid: 3 cameras x 25 seeds), per task and
    per camera success with Wilson intervals (the summary of :func:`summarise`; episode keys ``seed/camera``).
    ``expert_video``: the scripted expert's own video from the current state instead of the model's (the
    video-to-action's ceiling). ``selection``: the seeds are training seeds (50 on), for choosing a sampler's
    settings."""
    from robosteer.envs.metaworld import CAMERAS, check_task, instruction, release_pool
    from robosteer.envs.suites import get_suite

    goal = check_source(goal)
    for t in tasks:
        check_task(t)
    for c in cameras:
        if c not in CAMERAS:
            from robosteer.registry import did_you_mean

            raise RobosteerError(f"unknown MetaWorld camera {c!r}{did_you_mean(c, list(CAMERAS))}")
    for s in seeds:
        if selection and s < 50:
            raise RobosteerError(f"seed {s} is an evaluation seed; selection uses training seeds (50 on)")
        if not selection and not 0 <= s < 50:
            raise RobosteerError(f"MetaWorld evaluation seeds are 0..49 (training videos use 50 on), got {s}")
    size = model.spec.size if model is not None else 64
    if model is not None:
        if model.spec.env != "metaworld":
            raise RobosteerError(f"this video model was trained on {model.spec.env}; evaluate it there")
        missing = [t for t in tasks if instruction(t) not in model.spec.instructions]
        if missing:
            raise RobosteerError(f"the video model was not trained on {', '.join(missing)}; train it with --tasks "
                                 "including them")
    if spec.needs_goal and goal == "none" and not expert_video:
        raise RobosteerError(f"sampler {spec.label()} needs goal frames: pass --goal sim (or a generator)")
    t0 = time.time()
    bar = None
    if progress:
        from robosteer.progress import Bar

        bar = Bar(len(tasks) * len(seeds) * len(cameras), "video eval metaworld", "ep")
    records = []
    ep_tasks = [t for t in tasks for _ in seeds]
    ep_seeds = [s for _ in tasks for s in seeds]
    for cam in cameras:
        goals = None
        if not expert_video and (spec.needs_goal or goal != "none"):
            suite = get_suite("metaworld", tasks=tuple(tasks), camera=cam, image_size=size, max_steps=max_steps)
            ids = [suite.task_id(t) for t in ep_tasks]
            if goal == "sim":
                goals = sim_goals(suite, ids, ep_seeds, size, camera=cam)
            else:
                first = suite.make_env(ids, ep_seeds, frame_size=size, camera=cam)
                try:
                    frames = first.observe(np.arange(len(ids)))
                finally:
                    first.close()
                goals = generated_goals(goal, frames, [instruction(t) for t in ep_tasks])
        fn = expert_videos(model.spec.frames if model is not None else 7) if expert_video else model_videos(model, spec)
        for lo in range(0, len(ep_tasks), MW_CHUNK):  # one MuJoCo env (and renderers) per episode of a chunk
            sl = slice(lo, lo + MW_CHUNK)
            records += run_metaworld(fn, ep_tasks[sl], ep_seeds[sl], cam, size,
                                     None if goals is None else goals[sl], replan, max_steps,
                                     progress=bar.update if bar is not None else None)
            release_pool()
    if bar is not None:
        bar.close()
    label = "expert-video" if expert_video else f"video:{spec.label()}"
    header = {"planner": label + ("" if replan == "none" else "+replan"), "env": "metaworld",
              "sampler": asdict(spec), "goal": goal, "replan": replan, "cameras": list(cameras),
              "max_steps": max_steps, "seconds": time.time() - t0}
    res = summarise(records, header)
    per_cam = {}
    for task in res["tasks"]:
        rs = [r for r in records if r["task"] == task["task"]]
        task["cameras"] = {}
        for cam in cameras:
            k = sum(r["success"] for r in rs if r["camera"] == cam)
            m = sum(1 for r in rs if r["camera"] == cam)
            task["cameras"][cam] = {"episodes": m, "successes": k, "success": k / m if m else 0.0,
                                    "ci95": list(wilson(k, m))}
    for cam in cameras:
        k = sum(r["success"] for r in records if r["camera"] == cam)
        m = sum(1 for r in records if r["camera"] == cam)
        per_cam[cam] = {"episodes": m, "successes": k, "success": k / m if m else 0.0, "ci95": list(wilson(k, m))}
    res["cameras_summary"] = per_cam
    return res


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
                   replan: str = "none", progress: bool = False, trials: int = 1,
                   selection: bool = False, record: "set[int] | None" = None,
                   goal_only: bool = False) -> dict[str, Any]:
    """``model`` on MemTable-Goal episodes tasks x states x trials under ``spec``; the summary of
    :func:`summarise` (episode keys ``state/trial``). ``selection``: the states are training states used to
    choose a sampler's settings (never the evaluation states the result is reported on). Episodes in
    ``record`` (indices into tasks x states x trials) come back under ``recorded`` with their frames, videos and
    goal frame (arrays: drop the key before writing JSON)."""
    from robosteer.envs.memtable.goal import GOAL_TASKS
    from robosteer.envs.suites import get_suite

    goal = check_source(goal)
    if goal_only and goal == "none":
        raise RobosteerError("goal_only reads the plan from the goal frame: give a goal source")
    if spec.needs_goal and goal == "none":
        raise RobosteerError(f"sampler {spec.label()} needs goal frames: pass --goal sim (or a generator)")
    if model.spec.env != "memtable":
        raise RobosteerError(f"this video model was trained on {model.spec.env}; evaluate it there (--env {model.spec.env})")
    suite = get_suite("memtable")
    ep_tasks = [t for t in tasks for _ in states for _ in range(trials)]
    ep_states = [s for _ in tasks for s in states for _ in range(trials)]
    ep_trials = [j for _ in tasks for _ in states for j in range(trials)]
    for s in states:
        suite.check_state(s)
        if suite.is_eval_state(s) == selection:
            raise RobosteerError(f"state {s} is {'an evaluation' if selection else 'a training'} state; "
                                 + ("selection uses training states" if selection else
                                    f"evaluation states are 0..{suite.n_eval_states - 1}"))
    for t in set(ep_tasks):
        if GOAL_TASKS[t].instruction not in model.spec.instructions:
            raise RobosteerError(f"the video model was not trained on task {GOAL_TASKS[t].name}; train it with "
                                 f"--tasks including it")
    size = model.spec.size
    t0 = time.time()
    goals = None
    if spec.needs_goal or goal != "none" or goal_only:
        if goal == "sim":
            goals = sim_goals(suite, ep_tasks, ep_states, size)
        elif goal != "none":
            env_frames = suite.make_env(ep_tasks, ep_states, frame_size=size).observe(np.arange(len(ep_tasks)))
            goals = generated_goals(goal, env_frames, [GOAL_TASKS[t].instruction for t in ep_tasks])
    bar = None
    if progress:
        from robosteer.progress import Bar

        bar = Bar(len(ep_tasks), f"video eval {spec.label()}", "ep")
    fn = goal_videos(model.spec.frames) if goal_only else model_videos(model, spec)
    records = run_memtable(fn, ep_tasks, ep_states, size, goals, replan,
                           progress=bar.update if bar is not None else None, trials=ep_trials, record=record)
    if bar is not None:
        bar.close()
    label = "goal-frame-alone" if goal_only else f"video:{spec.label()}"
    header = {"planner": label + ("" if replan == "none" else "+replan"), "env": "memtable",
              "sampler": asdict(spec), "goal": goal, "replan": replan, "seconds": time.time() - t0}
    res = summarise(records, header)
    if record:
        res["recorded"] = {i: {**{k: records[i][k] for k in ("task", "seed", "success", "plans", "frames", "generated")},
                               "goal": None if goals is None else goals[i]} for i in record}
    return res


def summarise_chains(records: list[dict[str, Any]], header: dict[str, Any]) -> dict[str, Any]:
    """CALVIN's long-horizon metric: ``avg_seq_len``, the mean number of tasks done in a row (with a 95%
    normal interval), and the share of chains that get at least k tasks done, k = 1..L (Wilson intervals)."""
    done = np.array([r["completed"] for r in records], float)
    n = len(done)
    L = max(r["length"] for r in records)
    half = 1.96 * done.std(ddof=1) / np.sqrt(n) if n > 1 else 0.0
    at_least = [{"k": k, "share": float((done >= k).mean()), "ci95": list(wilson(int((done >= k).sum()), n))}
                for k in range(1, L + 1)]
    return {**header, "chains": n, "avg_seq_len": float(done.mean()), "avg_seq_len_ci95": [float(done.mean() - half),
                                                                                            float(done.mean() + half)],
            "at_least": at_least, "episodes": n, "successes": int(sum(r["success"] for r in records)),
            "tasks": [{"task": "chain", "episodes": n, "per_episode": [
                {"seed": r["seed"], "success": r["success"], "completed": r["completed"], "chain": r["chain"],
                 "videos": r["videos"]} for r in records]}]}


def evaluate_chains(model: Any, n_chains: int, spec: SamplerSpec, goal: str = "none", replan: str = "none",
                    progress: bool = False, trials: int = 1) -> dict[str, Any]:
    """``model`` on MemTable-Goal's evaluation chains 0..n_chains - 1 (each up to five tasks in one scene)."""
    from robosteer.diffusion.goals import sim_chain_goals
    from robosteer.envs.memtable.goal import GOAL_TASKS, N_CHAINS, chain

    goal = check_source(goal)
    if spec.needs_goal and goal != "sim":
        raise RobosteerError(f"sampler {spec.label()} on chains needs --goal sim (a goal per task of a chain)")
    if not 1 <= n_chains <= N_CHAINS:
        raise RobosteerError(f"--chains must be in 1..{N_CHAINS}, got {n_chains}")
    chains = [chain(i) for i in range(n_chains) for _ in range(trials)]
    missing = sorted({GOAL_TASKS[t].name for c in chains for t in c.tasks} -
                     {GOAL_TASKS[t].name for t in range(len(GOAL_TASKS)) if GOAL_TASKS[t].instruction in
                      model.spec.instructions})
    if missing:
        raise RobosteerError(f"chains use tasks the video model was not trained on: {', '.join(missing)} "
                             "(train it on every task: robosteer video train --tasks all)")
    t0 = time.time()
    goals = sim_chain_goals(chains, model.spec.size) if goal == "sim" and spec.needs_goal else None
    bar = None
    if progress:
        from robosteer.progress import Bar

        bar = Bar(len(chains), f"chains {spec.label()}", "chain")
    records = run_memtable(model_videos(model, spec), [], [], model.spec.size, goals, replan,
                           progress=bar.update if bar is not None else None,
                           trials=[j for _ in range(n_chains) for j in range(trials)], chains=chains)
    if bar is not None:
        bar.close()
    header = {"planner": f"video:{spec.label()}" + ("" if replan == "none" else "+replan"), "env": "memtable-chains",
              "sampler": asdict(spec), "goal": goal, "replan": replan, "seconds": time.time() - t0}
    return summarise_chains(records, header)


def write_eval(res: dict[str, Any], path: str | Path) -> Path:
    """The evaluation JSON, written atomically (:func:`robosteer.eval.evaluator.write_json`)."""
    from robosteer.eval.evaluator import write_json
    from robosteer.runs import environment

    write_json(path, {**res, "provenance": res.get("provenance") or environment()})
    return Path(path)


__all__ = ["MAX_REPLANS", "REPLANS", "STALL_STEPS", "episode_seed", "evaluate_chains", "evaluate_video",
           "evaluate_video_metaworld", "expert_videos", "goal_videos", "run_metaworld",
           "model_videos", "run_memtable", "summarise", "summarise_chains", "write_eval"]
