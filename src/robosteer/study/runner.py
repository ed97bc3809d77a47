"""The memory-planner study behind ``robosteer demo``, one command, resumable stage by stage.

It reproduces the comparisons of "Memory-Augmented VLM Planners for Long-Horizon VLA Control via RL"
(tables 4, 6 and 8) on the embedded default:

1. baselines: oracle, memoryless and ``none`` planners on the study task, and oracle and memoryless on every
   MemTable task (the report's per-task section);
2. an oracle SFT dataset (Permanence suite, with the swap-free curriculum) and the SFT warm start;
3. streaming GRPO from the warm start with the standard buffer, and the buffer ablations (reset, no-FIFO)
   trained the same way;
4. every condition evaluated greedily on held-out test seeds in ``eval_sets`` disjoint seed sets;
5. ``report.md``, ``report.html`` with plots and videos beside it, and ``study.json`` with every number.

A rerun skips what is finished and continues what was cut off.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any, Callable

from robosteer.envs.registry import get_task
from robosteer.errors import RobosteerError
from robosteer.runs import train_or_resume
from robosteer.study.presets import (BASELINES, StudyPreset, check_device, condition_name, env_procs,
                                     eval_seed_sets, get_preset, seeded)
from robosteer.study.results import Condition, cached_eval, evaluate_condition
from robosteer.study.stages import StageLedger, run_jobs


def run_study(preset: str | StudyPreset, out: str | Path, log: Callable[[str], None] = print,
              threads: int = 0, workers: int | None = None) -> dict[str, Any]:
    """Run (or resume) the study into ``out``; returns what ``study.json`` holds.

    ``workers > 1`` (None: the preset's ``workers``, else 1): the SFT evaluation and the GRPO conditions
    (train, then evaluate) run in that many processes side by side, each with ``threads // workers`` torch
    threads (one when ``threads`` is 0) and its share of the preset's env worker processes. The
    conditions are independent, so only their wall time changes; their numbers differ from a one-process run
    only by the thread count's effect on floating-point sums."""
    import torch

    from robosteer.envs.registry import resolve_tasks, split_seeds
    from robosteer.eval.evaluator import EvalSpec, write_json
    from robosteer.planners import make_planner
    from robosteer.rl.config import RLConfig
    from robosteer.rollout import RolloutConfig
    from robosteer.sft.dataset import build_dataset
    from robosteer.sft.config import preset as sft_preset
    from robosteer.sft.trainer import train_sft
    from robosteer.study.report import training_seed_summary, write_report

    p = get_preset(preset)
    check_device(p)  # before anything is written
    if workers is None:
        workers = p.workers or 1
    if workers < 1:
        raise RobosteerError(f"--workers must be >= 1, got {workers}")
    if not p.train_seeds or len(set(p.train_seeds)) != len(p.train_seeds) or min(p.train_seeds) < 0:
        raise RobosteerError(f"train_seeds must be distinct seeds >= 0, got {p.train_seeds}")
    save_every = sft_preset(p.sft_preset).save_every
    saved_steps = (p.sft_steps,) + tuple(range(save_every, p.sft_steps, save_every))
    if p.rl_init_step and p.rl_init_step not in saved_steps:
        raise RobosteerError(f"rl_init_step {p.rl_init_step}: SFT saves every {save_every} steps and at step "
                             f"{p.sft_steps}; choose one of those")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise RobosteerError(f"--out {out} exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    saved = out / "preset.json"
    now = json.loads(json.dumps(asdict(p)))
    if saved.exists() and {**now, **json.loads(saved.read_text())} != now:  # a field added since reads as now
        raise RobosteerError(f"{out} holds a study with another preset; choose a new --out or delete it")
    saved.write_text(json.dumps(now, indent=2) + "\n")
    if threads:
        torch.set_num_threads(threads)
    stages = StageLedger(log, out / "timings.json")
    t_all = time.perf_counter()
    sets = eval_seed_sets(p.eval_sets, p.eval_episodes)
    get_task(p.task)

    procs = env_procs(p)
    conditions: list[Condition] = []
    for b in BASELINES:
        conditions.append(stages.run(f"baseline {b}", lambda b=b: evaluate_condition(Condition(b, b), p.task, sets,
                                                                                     out, procs=procs)))

    def suite_baselines() -> list[dict[str, Any]]:
        rows = []
        for t in resolve_tasks("suite:all"):
            row: dict[str, Any] = {"task": t, "suite": get_task(t).suite}
            for name in ("oracle", "memoryless"):
                res = cached_eval(out / "evals" / f"suite-{t}-{name}.json",
                                  EvalSpec(t, name, split_seeds("test", p.suite_episodes), "test"),
                                  make_planner(name), RolloutConfig())
                row[name] = {"success": res["success_rate_all"], "ci95": res["success_ci95_all"],
                             "episodes": res["episodes"], "planner_stages": res["planner_stages"]}
            rows.append(row)
        return rows

    suite_rows = stages.run("suite baselines", suite_baselines)

    data = out / "sft-data"
    if not (data / "manifest.json").exists():
        if data.exists():  # a build cut off mid-way: datasets are immutable, start it again
            import shutil

            shutil.rmtree(data)
        perm = tuple(resolve_tasks("suite:permanence"))  # the embedded four (not their ManiSkill versions)
        stages.run("sft dataset", lambda: build_dataset(data, perm, p.sft_episodes, 16, swap_free=p.swap_free,
                                                        procs=procs))
    jobs = []
    rl_runs = {}
    rl_jobs = sum(1 + len(p.ablations_for(ts)) for ts in p.train_seeds)
    job_procs = env_procs(p, min(workers, rl_jobs))  # side by side, the jobs share the env processes
    place = {"device": p.device, "procs": job_procs}  # where a job's evaluation runs
    for ts in p.train_seeds:
        sft_seed = p.train_seeds[0] if p.shared_sft else ts
        sft_run = out / seeded("sft", sft_seed)
        if sft_seed == ts:
            sft_cfg = sft_preset(p.sft_preset, data=str(data), steps=p.sft_steps, threads=threads, seed=ts,
                                 device=p.device)
            # RL and the SFT row read step rl_init_step only: the run stops there (the schedule stays sft_steps')
            stages.run(seeded("sft", ts), lambda c=sft_cfg, r=sft_run: train_or_resume(train_sft, c, r, p.sft_steps,
                                                                                     p.rl_init_step or None))
        warm = sft_run / "last" if not p.rl_init_step else sft_run / "checkpoints" / f"{p.rl_init_step:06d}"
        if sft_seed == ts:
            jobs.append({"condition": Condition(seeded("sft", ts), f"ckpt:{warm}"), "task": p.task, "sets": sets,
                         "out": str(out), **place})
        for memory in ("standard",) + p.ablations_for(ts):
            name = condition_name(memory, ts)
            run = out / name
            # the budget written out (not 0): each condition's saved config names the number it ran with
            cfg = RLConfig(algo="grpo", init=f"ckpt:{warm}", task=p.task, memory=memory, steps=p.rl_steps,
                           group_size=p.group_size, groups_per_step=p.groups,
                           max_groups_drawn=p.rl_max_groups_drawn or 3 * p.groups, temperature=p.rl_temperature,
                           freeze=p.rl_freeze, credit=p.rl_credit, lr=p.rl_lr, epochs=p.rl_epochs, eval_every=0,
                           save_every=max(1, min(10, p.rl_steps // 4)), threads=threads, seed=ts,
                           device=p.device, procs=job_procs, draw_all=p.rl_draw_all, beta_kl=p.rl_beta_kl,
                           scale_std=p.rl_scale_std, reward=p.rl_reward, minibatch=p.rl_minibatch)
            rl_runs[name] = run
            jobs.append({"condition": Condition(name, f"ckpt:{run / 'last'}", memory), "task": p.task, "sets": sets,
                         "out": str(out), "rl": asdict(cfg), "run": str(run), "steps": p.rl_steps, **place})
    conditions += run_jobs(condition_job, jobs, workers, threads, stages, first=lambda j: bool(j.get("rl")))

    rows = [c.aggregate() for c in conditions]
    study = {"preset": asdict(p), "task": p.task, "eval_seed_sets": [[s[0], s[-1]] for s in sets],
             "conditions": rows, "train_seeds": list(p.train_seeds),
             "training_seeds": training_seed_summary(rows, p), "rl_runs": {k: str(v) for k, v in rl_runs.items()},
             "suite": suite_rows,
             "stage_seconds": stages.times, "wall_s": time.perf_counter() - t_all,
             "stage_seconds_total": stages.total, "wall_s_total": stages.wall_total,
             "invocations": stages.invocations,
             "command": f"robosteer demo --preset {p.name} --out {out}"}
    stages.run("report", lambda: write_report(out, study, rl_runs, p))
    study.update(stage_seconds=stages.times, stage_seconds_total=stages.total, wall_s_total=stages.wall_total)
    stages.save()
    write_json(out / "study.json", study)
    return study


def condition_job(job: dict[str, Any], threads: int = 0,
                  log: Callable[[str], None] | None = None) -> tuple[Condition, dict[str, float]]:
    """One condition of the study: GRPO training when the job has ``rl`` (resumed or skipped as
    :func:`robosteer.runs.train_or_resume` decides), then its evaluation. What a worker process runs; returns
    the evaluated condition and the wall time of each part."""
    import torch

    from robosteer.rl.config import RLConfig
    from robosteer.rl.trainer import train_rl

    if threads:
        torch.set_num_threads(threads)
    stages = StageLedger(log or (lambda m: print(m, flush=True)))
    c: Condition = job["condition"]
    if job.get("rl"):
        cfg = RLConfig(**{**job["rl"], "threads": threads or job["rl"]["threads"]})
        stages.run(f"train {c.name}", lambda: train_or_resume(train_rl, cfg, Path(job["run"]), job["steps"]))
    c = stages.run(f"eval {c.name}", lambda: evaluate_condition(c, job["task"], job["sets"], Path(job["out"]),
                                                                job.get("device", "cpu"), job.get("procs", 0)))
    return c, stages.times


__all__ = ["condition_job", "run_study"]
