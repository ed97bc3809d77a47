"""The main job (``robosteer demo``): the whole study of seed 000 on the embedded default, one command.

Stages, each resumable (a rerun skips what is finished and continues what was cut off):

1. baselines: oracle, memoryless and ``none`` planners on the study task, and oracle and memoryless on every
   MemTable task (the report's per-task section);
2. an oracle SFT dataset (Permanence suite, with the swap-free curriculum) and the SFT warm start;
3. streaming GRPO from the warm start with the standard buffer, and the buffer ablations (reset, no-FIFO)
   trained the same way;
4. every condition evaluated greedily on held-out test seeds in ``eval_sets`` disjoint seed sets: mean +- std
   across sets and a pooled Wilson interval;
5. ``report.md`` (tables in the seed's layout), PNG plots, ``report.html`` (plots and episode videos inline),
   ``study.json`` with every number.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

from robosteer.envs.memtable.tasks import SPLITS, get_task
from robosteer.errors import RobosteerError
from robosteer.eval.stats import mean_std, wilson


@dataclass(frozen=True)
class DemoPreset:
    name: str
    sft_episodes: int  # oracle episodes per Permanence task for the SFT dataset
    sft_preset: str  # robosteer.sft.trainer preset
    sft_steps: int
    rl_steps: int
    group_size: int
    groups: int
    eval_sets: int
    eval_episodes: int  # per set
    swap_free: float = 0.5  # SFT curriculum (see sft.dataset.build_dataset)
    rl_lr: float = 1e-4
    rl_epochs: int = 1
    task: str = "ButtonUnmaskSwap"
    ablations: tuple[str, ...] = ("reset", "no_fifo")
    videos: int = 2  # episodes rendered per planner in the HTML report
    suite_episodes: int = 50  # oracle and memoryless on every MemTable task (the report's per-task section)
    rl_init_step: int = 0  # RL starts from this SFT checkpoint (0: the last); the SFT row evaluates the same one
    rl_temperature: float = 1.0
    rl_freeze: str = "none"  # none | encoder | memory (RL trains the decoder only)
    rl_max_groups_drawn: int = 0  # DAPO budget per step (0: 3 x groups)


PRESETS: dict[str, DemoPreset] = {
    # CI and first contact: the whole pipeline in about three minutes on two cores; numbers are not meaningful
    "quick": DemoPreset("quick", sft_episodes=24, sft_preset="quick", sft_steps=120, rl_steps=2, group_size=4,
                        groups=1, eval_sets=5, eval_episodes=4, videos=1, suite_episodes=4),
    # the study: at most 20 minutes on this 2-core machine
    "default": DemoPreset("default", sft_episodes=1000, sft_preset="default", sft_steps=1250, rl_steps=20,
                          group_size=8, groups=4, eval_sets=5, eval_episodes=100, rl_lr=1e-4, rl_epochs=1),
    # the configuration in which GRPO beats its warm start (README, issue 4): all SFT data, RL from SFT step
    # 1,000 (room left: val 0.41 against the final checkpoint's 0.54), 16 groups a step, temperature 0.7, the
    # frame memory frozen, 160 steps per condition, 5 x 200 test episodes. Hours on this 2-core machine.
    "study": DemoPreset("study", sft_episodes=2000, sft_preset="default", sft_steps=1250, rl_steps=160,
                        group_size=8, groups=16, eval_sets=5, eval_episodes=200, rl_lr=1e-4, rl_init_step=1000,
                        rl_temperature=0.7, rl_freeze="memory", rl_max_groups_drawn=48),
}

BASELINES = ("oracle", "memoryless", "none")
LABELS = {"standard": "standard buffer", "reset": "buffer reset", "no_fifo": "no FIFO window"}


def eval_seed_sets(n_sets: int, per_set: int) -> list[list[int]]:
    """Disjoint consecutive blocks of the test split's first ``n_sets * per_set`` seeds."""
    lo = SPLITS["test"][0]
    return [list(range(lo + j * per_set, lo + (j + 1) * per_set)) for j in range(n_sets)]


@dataclass
class Condition:
    """One evaluated row of the study."""

    name: str  # e.g. "grpo", "sft", "oracle"
    planner: str  # planner spec (oracle / ckpt:PATH)
    memory: str = "standard"
    sets: list[dict[str, Any]] = field(default_factory=list)  # one summary per eval seed set

    def aggregate(self) -> dict[str, Any]:
        per_set = [s["success_rate"] for s in self.sets]  # over valid episodes, as the seed reports
        per_set_all = [s["success_rate_all"] for s in self.sets]
        k = sum(s["successes"] for s in self.sets)
        n = sum(s["episodes"] for s in self.sets)
        nv = sum(s["valid_episodes"] for s in self.sets)
        kv = sum(round(s["success_rate"] * s["valid_episodes"]) for s in self.sets)
        m, sd = mean_std(per_set)
        ma, sda = mean_std(per_set_all)
        return {"name": self.name, "planner": self.planner, "memory": self.memory, "episodes": n,
                "valid_episodes": nv, "success_mean": m, "success_std": sd, "success_all_mean": ma,
                "success_all_std": sda, "pooled_success": kv / nv if nv else 0.0,
                "pooled_ci95": list(wilson(kv, nv)), "pooled_success_all": k / n if n else 0.0,
                "pooled_ci95_all": list(wilson(k, n)), "per_set": per_set,
                "mean_progress": sum(s["mean_progress"] * s["episodes"] for s in self.sets) / max(1, n),
                "invalid_outputs": _merge([s["invalid_outputs"] for s in self.sets]),
                "stage_funnel": _merge_funnels([s.get("stage_funnel", []) for s in self.sets]),
                "outcomes": {k: v for s in self.sets for k, v in s.get("outcomes", {}).items()}}


def _merge(dicts: list[dict[str, int]]) -> dict[str, int]:
    out: dict[str, int] = {}
    for d in dicts:
        for k, v in d.items():
            out[k] = out.get(k, 0) + v
    return out


def _merge_funnels(funnels: list[list[dict]]) -> list[dict]:
    rows: dict[int, dict] = {}
    for f in funnels:
        for r in f:
            row = rows.setdefault(r["stage"], {"stage": r["stage"], "verb": r.get("verb", ""), "driver": r["driver"],
                                               "reached": 0, "passed": 0})
            row["reached"] += r["reached"]
            row["passed"] += r["passed"]
    return [rows[k] for k in sorted(rows)]


class _Stages:
    """Wall time per stage, for the report: this invocation's (``times``) and, with a ``ledger`` file, the sum
    over every invocation that worked on the study (``total``, ``wall_total``, ``invocations``), so a resumed
    study still reports what its stages cost. The ledger is rewritten after each stage; a run killed mid-stage
    adds nothing for that stage."""

    def __init__(self, log: Callable[[str], None], ledger: Path | None = None):
        self.times: dict[str, float] = {}
        self.log = log
        self.ledger = ledger
        self.total: dict[str, float] = {}
        self.wall_before, self.invocations = 0.0, 1
        self.t0 = time.perf_counter()
        if ledger is not None and ledger.exists():
            try:
                d = json.loads(ledger.read_text())
                self.total = {str(k): float(v) for k, v in d["stage_seconds"].items()}
                self.wall_before, self.invocations = float(d["wall_s"]), int(d["invocations"]) + 1
            except (ValueError, KeyError, TypeError, AttributeError):
                log(f"[demo] {ledger} is unreadable; timings of earlier runs are not counted")
                self.total = {}

    @property
    def wall_total(self) -> float:
        return self.wall_before + time.perf_counter() - self.t0

    def add(self, name: str, seconds: float) -> None:
        self.times[name] = self.times.get(name, 0.0) + seconds
        self.total[name] = self.total.get(name, 0.0) + seconds
        self.save()

    def save(self) -> None:
        if self.ledger is not None:
            self.ledger.write_text(json.dumps({"invocations": self.invocations, "wall_s": self.wall_total,
                                               "stage_seconds": self.total}, indent=2) + "\n")

    def run(self, name: str, fn: Callable[[], Any]) -> Any:
        t0 = time.perf_counter()
        self.log(f"[demo] {name} ...")
        out = fn()
        self.add(name, time.perf_counter() - t0)
        self.log(f"[demo] {name} done in {self.times[name]:.0f}s")
        return out


def run_demo(preset: str | DemoPreset, out: str | Path, log: Callable[[str], None] = print,
             threads: int = 0, workers: int = 1) -> dict[str, Any]:
    """Run (or resume) the study into ``out``; returns what ``study.json`` holds.

    ``workers > 1``: the SFT evaluation and the three GRPO conditions (train, then evaluate) run in that many
    processes side by side, each with ``threads // workers`` torch threads (one when ``threads`` is 0). The
    conditions are independent, so only their wall time changes; their numbers differ from a one-process run
    only by the thread count's effect on floating-point sums."""
    import torch

    from robosteer.envs.memtable.tasks import resolve_tasks
    from robosteer.eval.evaluator import EvalSpec, write_json
    from robosteer.planners import make_planner
    from robosteer.rl.trainer import RLConfig
    from robosteer.rollout.driver import RolloutConfig
    from robosteer.sft.dataset import build_dataset
    from robosteer.sft.trainer import preset as sft_preset
    from robosteer.sft.trainer import train_sft

    if isinstance(preset, str) and preset not in PRESETS:
        from robosteer.registry import did_you_mean

        raise RobosteerError(f"unknown preset {preset!r}{did_you_mean(preset, list(PRESETS))}")
    p = PRESETS[preset] if isinstance(preset, str) else preset
    if workers < 1:
        raise RobosteerError(f"--workers must be >= 1, got {workers}")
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
    if saved.exists() and json.loads(saved.read_text()) != json.loads(json.dumps(asdict(p))):
        raise RobosteerError(f"{out} holds a study with another preset; choose a new --out or delete it")
    saved.write_text(json.dumps(asdict(p), indent=2) + "\n")
    if threads:
        torch.set_num_threads(threads)
    stages = _Stages(log, out / "timings.json")
    t_all = time.perf_counter()
    sets = eval_seed_sets(p.eval_sets, p.eval_episodes)
    get_task(p.task)

    def evaluate_condition(c: Condition) -> Condition:
        return _evaluate_condition(c, p.task, sets, out)

    conditions: list[Condition] = []
    for b in BASELINES:
        conditions.append(stages.run(f"baseline {b}", lambda b=b: evaluate_condition(Condition(b, b))))

    def suite_baselines() -> list[dict[str, Any]]:
        from robosteer.envs.memtable.tasks import split_seeds

        rows = []
        for t in resolve_tasks("suite:all"):
            row: dict[str, Any] = {"task": t, "suite": get_task(t).suite}
            for name in ("oracle", "memoryless"):
                res = _cached_eval(out / "evals" / f"suite-{t}-{name}.json",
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
        stages.run("sft dataset", lambda: build_dataset(data, perm, p.sft_episodes, 16, swap_free=p.swap_free))
    sft_run = out / "sft"
    sft_cfg = sft_preset(p.sft_preset, data=str(data), steps=p.sft_steps, threads=threads)
    stages.run("sft", lambda: _train_or_resume(train_sft, sft_cfg, sft_run, p.sft_steps))
    warm = sft_run / "last" if not p.rl_init_step else sft_run / "checkpoints" / f"{p.rl_init_step:06d}"

    jobs = [{"condition": Condition("sft", f"ckpt:{warm}"), "task": p.task, "sets": sets, "out": str(out)}]
    rl_runs = {}
    for memory in ("standard",) + tuple(p.ablations):
        name = "grpo" if memory == "standard" else f"grpo-{memory.replace('_', '-')}"
        run = out / name
        cfg = RLConfig(algo="grpo", init=f"ckpt:{warm}", task=p.task, memory=memory, steps=p.rl_steps,
                       group_size=p.group_size, groups_per_step=p.groups,
                       max_groups_drawn=p.rl_max_groups_drawn or 3 * p.groups, temperature=p.rl_temperature,
                       freeze=p.rl_freeze, lr=p.rl_lr, epochs=p.rl_epochs, eval_every=0,
                       save_every=max(1, min(10, p.rl_steps // 4)), threads=threads)
        rl_runs[name] = run
        jobs.append({"condition": Condition(name, f"ckpt:{run / 'last'}", memory), "task": p.task, "sets": sets,
                     "out": str(out), "rl": asdict(cfg), "run": str(run), "steps": p.rl_steps})
    conditions += _run_jobs(jobs, workers, threads, stages)

    from robosteer.eval.study_report import write_report

    rows = [c.aggregate() for c in conditions]
    study = {"preset": asdict(p), "task": p.task, "eval_seed_sets": [[s[0], s[-1]] for s in sets],
             "conditions": rows, "rl_runs": {k: str(v) for k, v in rl_runs.items()}, "suite": suite_rows,
             "stage_seconds": stages.times, "wall_s": time.perf_counter() - t_all,
             "stage_seconds_total": stages.total, "wall_s_total": stages.wall_total,
             "invocations": stages.invocations,
             "command": f"robosteer demo --preset {p.name} --out {out}"}
    stages.run("report", lambda: write_report(out, study, rl_runs, p))
    study.update(stage_seconds=stages.times, stage_seconds_total=stages.total, wall_s_total=stages.wall_total)
    stages.save()
    write_json(out / "study.json", study)
    return study


def _cached_eval(path: Path, spec: Any, planner: Any, cfg: Any) -> dict[str, Any]:
    """The evaluation summary at ``path``, or evaluate ``spec`` and write it there. Per-episode rows are cut
    down to ``outcomes`` (seed -> success over all episodes, an invalid one failing), which the report's paired
    tests read; a summary written before outcomes were kept is evaluated again (greedy, so the same numbers)."""
    from robosteer.eval.evaluator import evaluate, write_json

    if path.exists():
        res = json.loads(path.read_text())
        if "outcomes" in res:
            return res
    res = evaluate(spec, planner, cfg)
    res["outcomes"] = {str(r["seed"]): bool(r["success"]) for r in res.pop("per_episode")}
    write_json(path, res)
    return res


def _evaluate_condition(c: Condition, task: str, sets: list[list[int]], out: Path) -> Condition:
    """Evaluate ``c`` greedily on every seed set (a set already written under ``out/evals`` is read back)."""
    from robosteer.eval.evaluator import EvalSpec
    from robosteer.memory.window import MemoryMode
    from robosteer.planners import make_planner
    from robosteer.rollout.driver import RolloutConfig

    planner = make_planner(c.planner)
    cfg = RolloutConfig(memory=MemoryMode.parse(c.memory))
    for j, seeds in enumerate(sets):
        c.sets.append(_cached_eval(out / "evals" / f"{c.name}-set{j}.json", EvalSpec(task, c.planner, seeds, "test"),
                                   planner, cfg))
    return c


def _condition_job(job: dict[str, Any], threads: int = 0,
                   log: Callable[[str], None] | None = None) -> tuple[Condition, dict[str, float]]:
    """One condition of the study: GRPO training when the job has ``rl`` (resumed or skipped as
    :func:`_train_or_resume` decides), then its evaluation. What a worker process runs; returns the evaluated
    condition and the wall time of each part."""
    import torch

    from robosteer.rl.trainer import RLConfig, train_rl

    if threads:
        torch.set_num_threads(threads)
    stages = _Stages(log or (lambda m: print(m, flush=True)))
    c: Condition = job["condition"]
    if job.get("rl"):
        cfg = RLConfig(**{**job["rl"], "threads": threads or job["rl"]["threads"]})
        stages.run(f"train {c.name}", lambda: _train_or_resume(train_rl, cfg, Path(job["run"]), job["steps"]))
    c = stages.run(f"eval {c.name}", lambda: _evaluate_condition(c, job["task"], job["sets"], Path(job["out"])))
    return c, stages.times


def _exit_with_parent(parent: int) -> None:
    """In a worker: exit as soon as the demo process is gone (killed with SIGKILL, say), so no orphan keeps
    writing a run folder that a resumed demo is about to continue."""
    import threading

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, daemon=True).start()


def _run_jobs(jobs: list[dict[str, Any]], workers: int, threads: int, stages: _Stages) -> list[Condition]:
    """Run the condition jobs in order in this process, or ``workers`` at a time in worker processes (the GRPO
    runs, the longest, first); conditions come back in job order."""
    if workers <= 1:
        out = []
        for job in jobs:
            c, times = _condition_job(job, 0, stages.log)
            for k, v in times.items():
                stages.add(k, v)
            out.append(c)
        return out
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    per = max(1, threads // workers) if threads else 1
    order = sorted(range(len(jobs)), key=lambda j: not jobs[j].get("rl"))
    t0 = time.perf_counter()
    stages.log(f"[demo] {len(jobs)} conditions in {workers} worker processes ({per} torch thread(s) each) ...")
    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"), initializer=_exit_with_parent,
                             initargs=(os.getpid(),)) as pool:
        futs = {j: pool.submit(_condition_job, jobs[j], per) for j in order}
        done = {j: f.result() for j, f in futs.items()}
    for j in range(len(jobs)):
        for k, v in done[j][1].items():
            stages.add(k, v)
    stages.add("conditions in parallel (wall)", time.perf_counter() - t0)
    return [done[j][0] for j in range(len(jobs))]


def _train_or_resume(fn: Callable[..., Any], cfg: Any, run: Path, steps: int) -> Any:
    """Train ``run`` to ``steps``: fresh, resumed from its last checkpoint, or skipped when already done."""
    last = run / "last"
    if last.exists():
        state = last.resolve() / "train_state.pt"
        import torch

        done = int(torch.load(state, weights_only=True, map_location="cpu")["step"]) if state.exists() else 0
        if done >= steps:
            return None
        return fn(cfg, run, resume=True)
    if run.exists():  # started but never checkpointed: start it again
        import shutil

        shutil.rmtree(run)
    return fn(cfg, run)


__all__ = ["BASELINES", "DemoPreset", "PRESETS", "eval_seed_sets", "run_demo"]
