"""The memory planner's commands: tasks, eval, compare, render, demo, train, probe."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from robosteer.cli.common import (DEVICES_HELP, _hf_settings, _launch, _make_planner, _oracle_stages, _out_path, _say,
                                  _train_with_progress, app, console)
from robosteer.config import config_options
from robosteer.errors import RobosteerError
from robosteer.progress import Bar
from robosteer.rl.config import RLConfig


@app.command()
def tasks() -> None:
    """List tasks with their suite, simulator and difficulties: MemTable's, their ManiSkill3 versions and the
    task adapters installed packages declare (entry points ``robosteer.tasks``); any command also takes a
    user's adapter as ``--task module:AdapterClass``."""
    from robosteer.envs.registry import TASKS, entry_point_tasks, get_task

    table = Table(title="Tasks")
    for col in ("task", "suite", "simulator", "difficulties", "default", "stages (default difficulty)"):
        table.add_column(col)
    names = TASKS.names()
    for name in names + [n for n in entry_point_tasks() if n not in names]:
        try:
            t = get_task(name)
        except RobosteerError as e:  # an installed package's adapter that does not load
            table.add_row(name, "", "", "", "", f"does not load: {e}")
            continue
        spec = t.spec(0)
        table.add_row(name, t.suite, t.simulator, ", ".join(t.difficulties), t.default_difficulty,
                      " > ".join(s.verb for s in spec.stages))
    console.print(table)


@app.command("eval")
def eval_cmd(
    task: str = typer.Option(..., "--task", help="Task name (see `robosteer tasks`), or suite:all | "
                                                  "suite:counting | suite:permanence | suite:referential | "
                                                  "suite:imitation."),
    planner: str = typer.Option("oracle", "--planner", help="oracle | memoryless | none | ckpt:PATH | hf"),
    model: Optional[str] = typer.Option(None, "--model", help="With --planner hf: a local Qwen2.5-VL / Qwen3-VL folder."),
    hf: Optional[list[str]] = typer.Option(None, "--hf", help="With --planner hf: a setting KEY=VALUE (HFConfig: "
                                                                 "lora_rank, image_size, ...), repeatable."),
    episodes: int = typer.Option(200, "--episodes", help="Episodes (first N seeds of the split)."),
    split: str = typer.Option("test", "--split", help="train | val | test (held out)."),
    seeds: Optional[str] = typer.Option(None, "--seeds", help="Explicit inclusive range A-B; overrides --split."),
    difficulty: Optional[str] = typer.Option(None, "--difficulty", help="easy | medium | hard (task default)."),
    memory: str = typer.Option("standard", "--memory", help="standard | reset | no-fifo | none"),
    oracle_stages: str = typer.Option("task", "--oracle-stages",
                                      help="Stage verbs the oracle drives: 'task' (each task's default: the "
                                           "stages that need no memory), a list like press,place, or 'none'."),
    batch_size: int = typer.Option(64, "--batch-size", help="Episodes stepped in lock-step."),
    actor: str = typer.Option("grounded", "--actor",
                              help="grounded (in process) or an actor server, e.g. ws://127.0.0.1:8000."),
    ray_workers: int = typer.Option(0, "--ray-workers", min=0, help="Run the envs in N Ray workers (0: here)."),
    procs: int = typer.Option(0, "--procs", min=0, help="Run the envs in N worker processes of this host (0: here)."),
    device: str = typer.Option("auto", "--device", help="Where a learned planner runs: auto (cuda when available) "
                                                        "| cpu | cuda[:N]."),
    json_path: Optional[Path] = typer.Option(None, "--json", help="Write the full result here."),
) -> None:
    """Evaluate a planner on held-out seeds; prints a table and writes JSON."""
    from robosteer.envs.registry import get_task, parse_seed_range, resolve_tasks, split_seeds
    from robosteer.eval.evaluator import EvalSpec, evaluate, suite_summary, write_json
    from robosteer.memory.window import MemoryMode
    from robosteer.rollout import RolloutConfig

    tasks = resolve_tasks(task)
    diffs = {t: get_task(t).check_difficulty(difficulty) for t in tasks}
    if batch_size < 1:
        raise RobosteerError(f"--batch-size must be >= 1, got {batch_size}")
    if seeds is not None:
        seed_list, split_name = parse_seed_range(seeds), "custom"
    else:
        seed_list, split_name = split_seeds(split, episodes), split
    from robosteer.runs import resolve_device

    dev = resolve_device(device)
    if ray_workers and procs:
        raise RobosteerError("give --ray-workers or --procs, not both")
    pl = _make_planner(planner, model, hf)
    if hasattr(pl, "to") and planner != "hf":  # an hf planner is placed by its own settings
        pl.to(dev)
    if actor != "grounded" and not actor.startswith(("ws://", "wss://")):
        raise RobosteerError(f"--actor must be 'grounded' or a ws:// URL, got {actor!r}")
    cfg = RolloutConfig(memory=MemoryMode.parse(memory), oracle_stages=_oracle_stages(oracle_stages),
                        actor="" if actor == "grounded" else actor, workers=ray_workers, procs=procs)
    out = _out_path(json_path)
    rows = []
    with Bar(len(seed_list) * len(tasks), f"eval {task} / {planner}", "episodes", terminal=console.is_terminal) as bar:
        for t in tasks:
            spec = EvalSpec(t, planner, seed_list, split_name, diffs[t], batch_size)
            rows.append(evaluate(spec, pl, cfg, progress=bar.update))
    _print_eval(rows)
    res = rows[0]
    if len(tasks) > 1:
        res = {"suite": task, "planner": planner, "tasks": rows, "suites": suite_summary(rows)}
        _print_suites(res["suites"])
    if out is not None:
        write_json(out, res)
        console.print(f"wrote {out}")


def _print_suites(suites: dict[str, dict]) -> None:
    table = Table(title="per suite")
    for col in ("suite", "tasks", "mean of task success", "pooled success", "95% CI (pooled)"):
        table.add_column(col, justify="left" if col == "suite" else "right")
    for name, s in suites.items():
        lo, hi = s["pooled_ci95"]
        table.add_row(name, str(s["tasks"]), f"{s['mean_success']:.3f}", f"{s['pooled_success']:.3f}",
                      f"[{lo:.3f}, {hi:.3f}]")
    console.print(table)


def _print_eval(rows: list[dict]) -> None:
    table = Table()
    for col in ("task", "planner", "memory", "split", "episodes", "valid", "success", "95% CI", "progress",
                "env steps/s"):
        table.add_column(col, justify="right" if col not in ("task", "planner", "memory", "split") else "left")
    for r in rows:
        lo, hi = r["success_ci95"]
        table.add_row(r["task"], r["planner"], r["memory"], f"{r['split']} {r['seeds']}", str(r["episodes"]),
                      str(r["valid_episodes"]), f"{r['success_rate']:.3f}", f"[{lo:.3f}, {hi:.3f}]",
                      f"{r['mean_progress']:.3f}", f"{r['env_steps_per_s']:,.0f}")
    console.print(table)
    for r in rows:
        funnel = r.get("stage_funnel") or []
        if len(funnel) > 1:
            steps = "  ".join(f"{f['stage']}:{f.get('verb', '')}({f['driver'][:1]}) {f['passed']}/{f['reached']}"
                              for f in funnel)
            console.print(f"{r['task']} / {r['planner']} stages passed/reached: {steps}")


@app.command()
def compare(
    a: Path = typer.Argument(..., help="Evaluation JSON of planner A (`robosteer eval ... --json A.json`)."),
    b: Path = typer.Argument(..., help="Evaluation JSON of planner B, on the same task and seeds."),
    task: Optional[str] = typer.Option(None, "--task", help="Pair one task's episodes only (of a suite's JSON)."),
    json_path: Optional[Path] = typer.Option(None, "--json", help="Write the comparison here."),
) -> None:
    """Pair two evaluations seed by seed: who succeeds where the other fails, and the exact McNemar p."""
    from robosteer.eval.compare import compare_files
    from robosteer.eval.evaluator import write_json

    out = _out_path(json_path)
    r = compare_files(a, b, task=task)
    table = Table(title=f"paired on {r['n']} episodes ({', '.join(r['a']['tasks'])})")
    for col in ("", "planner", "memory", "success", "95% CI", "succeeds alone"):
        table.add_column(col)
    for side, alone in (("a", r["only_a"]), ("b", r["only_b"])):
        s = r[side]
        table.add_row(side.upper(), s["planner"], s["memory"], f"{s['success']:.3f}",
                      f"[{s['ci95'][0]:.3f}, {s['ci95'][1]:.3f}]", str(alone))
    console.print(table)
    console.print(f"A - B = {r['difference']:+.3f}; both succeed {r['both']}, neither {r['neither']}; "
                  f"exact McNemar p = {r['p_mcnemar']:.2g}")
    if r["unpaired_a"] or r["unpaired_b"]:
        console.print(f"not paired: {r['unpaired_a']} episodes of A, {r['unpaired_b']} of B (seeds the other lacks)")
    if out is not None:
        write_json(out, r)
        console.print(f"wrote {out}")


@app.command()
def render(
    task: str = typer.Option(..., "--task"),
    seed: int = typer.Option(..., "--seed", min=0),
    planner: str = typer.Option("oracle", "--planner"),
    model: Optional[str] = typer.Option(None, "--model", help="With --planner hf: a local Qwen2.5-VL / Qwen3-VL folder."),
    hf: Optional[list[str]] = typer.Option(None, "--hf", help="With --planner hf: a setting KEY=VALUE (HFConfig: "
                                                                 "lora_rank, image_size, ...), repeatable."),
    out: Path = typer.Option(Path("episode.gif"), "--out", help="GIF path."),
    difficulty: Optional[str] = typer.Option(None, "--difficulty"),
    memory: str = typer.Option("standard", "--memory"),
    oracle_stages: str = typer.Option("task", "--oracle-stages"),
    fps: int = typer.Option(20, "--fps", min=1, max=60),
) -> None:
    """Write an episode video: the frame, the current subgoal, the recent window and the keyframe buffer."""
    from robosteer.envs.registry import get_task
    from robosteer.eval.video import write_gif
    from robosteer.memory.window import MemoryMode
    from robosteer.rollout import RolloutConfig, rollout

    t = get_task(task)
    diff = t.check_difficulty(difficulty)
    path = _out_path(out, ".gif", "--out")
    cfg = RolloutConfig(memory=MemoryMode.parse(memory), oracle_stages=_oracle_stages(oracle_stages))
    res = rollout(task, [seed], _make_planner(planner, model, hf), cfg, diff, keep_frames=True, record_every=1)[0]
    write_gif(res, path, fps=fps)
    console.print(f"{task} seed {seed}: {res.status} ({res.reason}), progress {res.progress:.2f}, "
                  f"{res.steps} steps -> {path}")


@app.command()
def demo(
    study_: str = typer.Option("memory", "--study",
                               help="memory: the memory-planner study | prompt: soft prompt and attention prefix "
                                    "GRPO on the frozen tiny VLA | guidance: samplers of a frozen video planner"),
    preset: str = typer.Option("auto", "--preset",
                               help="memory: auto (gpu where CUDA is present, else default) | quick (about 3 min, "
                                    "CI) | default (the CPU preset, at most 20 min) | gpu (one GPU; about 7 "
                                    "min on an H100) | lite (all SFT data, about 23 min) | study (GRPO at 16 "
                                    "groups a step from SFT step 1,000: hours). prompt: quick (about 3 min) | "
                                    "default (at most 25 min). guidance: quick | default"),
    out: Optional[Path] = typer.Option(None, "--out", help="Study folder (a rerun resumes it; default "
                                                           "runs/demo, runs/demo-prompt or runs/demo-guidance)."),
    threads: int = typer.Option(0, "--threads", min=0, help="torch threads (0: torch's default)."),
    workers: int = typer.Option(0, "--workers", min=0,
                                help="memory study: processes that train and evaluate the GRPO conditions side "
                                     "by side (0: the gpu preset's 5, else one per CPU core, at most 4; 1: all "
                                     "in this process)."),
) -> None:
    """The main job on the embedded default. --study memory (the default): baselines, SFT warm start,
    streaming GRPO and the buffer ablations trained the same way, each evaluated on held-out test seeds over 5
    seed sets. --study prompt: a behaviour-cloned frozen VLA, soft prompt and prefix GRPO by batch and by
    state, curriculum and BC warm start, each paired with vanilla on the evaluation states. Both write
    report.md, report.html, PNG plots and study.json; a rerun continues where it stopped."""
    import os

    from rich.table import Table

    from robosteer import dist

    if dist.env_size() > 1:  # its stages run in worker processes of their own, which must not join the group
        raise RobosteerError("robosteer demo runs as one process (its GRPO conditions train side by side in "
                             "--workers processes); start it without torchrun")
    if study_ != "memory" and preset == "auto":
        preset = "default"
    if study_ == "prompt":
        _demo_prompt(preset, out or Path("runs/demo-prompt"), threads)
        return
    if study_ == "guidance":
        _demo_guidance(preset, out or Path("runs/demo-guidance"), threads)
        return
    if study_ != "memory":
        raise RobosteerError(f"unknown --study {study_!r}; choose memory, prompt or guidance")
    out = out or Path("runs/demo")
    from robosteer.study import run_study
    from robosteer.study.presets import auto_preset, get_preset
    from robosteer.study.report import wall_text

    if preset == "auto":
        preset, why = auto_preset()
        _say(f"preset {preset}: {why}")
    p = get_preset(preset)  # (run_study refuses a CUDA preset without CUDA before it writes anything)
    if p.device != "cpu":  # the conditions share the GPU (the preset's number side by side) and the cores
        workers = workers or p.workers or 1
    study = run_study(p, out, log=lambda m: console.print(m, markup=False, highlight=False), threads=threads,
                     workers=workers or max(1, min(4, os.cpu_count() or 1)))
    table = Table(title=f"{study['task']}: held-out test seeds, {len(study['eval_seed_sets'])} seed sets")
    for col in ("condition", "memory", "success (mean ± std)", "pooled 95% CI", "valid/episodes", "progress"):
        table.add_column(col)
    for r in study["conditions"]:
        lo, hi = r["pooled_ci95"]
        table.add_row(r["name"], r["memory"], f"{r['success_mean']:.3f} ± {r['success_std']:.3f}",
                      f"[{lo:.3f}, {hi:.3f}]", f"{r['valid_episodes']}/{r['episodes']}", f"{r['mean_progress']:.3f}")
    console.print(table)
    console.print(f"wrote {out / 'report.md'}, {out / 'report.html'}, {out / 'study.json'} in {wall_text(study)}")


def _demo_guidance(preset: str, out: Path, threads: int) -> None:
    from rich.table import Table

    from robosteer.study.guidance import get_guidance_preset, run_guidance_study

    p = get_guidance_preset(preset)
    study = run_guidance_study(p, out, log=lambda m: console.print(m, markup=False, highlight=False), threads=threads,
                               command=f"robosteer demo --study guidance --preset {preset} --out {out}")
    for key, title in (("table1", "No-Replan"), ("table2", "Full")):
        table = Table(title=f"{title}: {', '.join(study['tasks'])}, paired with plain DDIM")
        for col in ("row", "success (mean ± std)", "pooled 95% CI", "vs plain DDIM", "McNemar p"):
            table.add_column(col)
        for r in study[key]:
            pr = r.get("paired")
            table.add_row(r["name"], f"{r['success_mean']:.3f} ± {r['success_std']:.3f}",
                          f"[{r['pooled_ci95'][0]:.3f}, {r['pooled_ci95'][1]:.3f}]",
                          f"{pr['difference']:+.3f}" if pr else "", f"{pr['p_mcnemar']:.3g}" if pr else "")
        console.print(table)
    console.print(f"wrote {out / 'report.md'}, {out / 'report.html'}, {out / 'study.json'} in "
                  f"{study['wall_s'] / 60:.1f} min")


def _demo_prompt(preset: str, out: Path, threads: int) -> None:
    from rich.table import Table

    from robosteer.study.prompt import get_prompt_preset, run_prompt_study

    p = get_prompt_preset(preset)
    study = run_prompt_study(p, out, log=lambda m: console.print(m, markup=False, highlight=False), threads=threads,
                             command=f"robosteer demo --study prompt --preset {preset} --out {out}")
    table = Table(title=f"{study['task']}: evaluation states, {p.eval_sets} seed sets, paired with vanilla")
    for col in ("row", "success (mean ± std)", "pooled 95% CI", "vs vanilla", "McNemar p", "median grad norm"):
        table.add_column(col)
    for r in study["rows"]:
        pr, tr = r.get("paired"), r.get("train")
        table.add_row(r["name"], f"{r['success_mean']:.3f} ± {r['success_std']:.3f}",
                      f"[{r['pooled_ci95'][0]:.3f}, {r['pooled_ci95'][1]:.3f}]",
                      f"{pr['difference']:+.3f}" if pr else "", f"{pr['p_mcnemar']:.3g}" if pr else "",
                      f"{tr['grad_norm_median']:.3g}" if tr else "")
    console.print(table)
    console.print(f"wrote {out / 'report.md'}, {out / 'report.html'}, {out / 'study.json'} in "
                  f"{study['wall_s'] / 60:.1f} min")


@app.command()
@config_options(RLConfig, skip=("init", "task"),
                flags={"group_size": ("--group-size", "-k"), "groups_per_step": ("--groups",),
                       "workers": ("--ray-workers",)})
def train(
    out: Path = typer.Option(..., "--out", help="Run folder, e.g. runs/grpo."),
    init: str = typer.Option("", "--init", help="Warm start, e.g. ckpt:runs/sft/last (also the KL reference)."),
    task: str = typer.Option("ButtonUnmaskSwap", "--task", help="A task, suite:NAME or a comma list (a task per group)."),
    preset_: str = typer.Option("default", "--preset", help="default | study (robosteer.rl.config.RL_PRESETS)"),
    planner: str = typer.Option("", "--planner", help="Without --init: hf (start from --model with a fresh LoRA)."),
    model: Optional[str] = typer.Option(None, "--model", help="With --planner hf: a local Qwen2.5-VL / Qwen3-VL folder."),
    hf: Optional[list[str]] = typer.Option(None, "--hf", help="With --planner hf: a setting KEY=VALUE (HFConfig: "
                                                                 "lora_rank, image_size, ...), repeatable."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out from its last checkpoint."),
    devices: int = typer.Option(1, "--devices", help=DEVICES_HELP),
    overrides: dict = None,
) -> None:
    """Streaming GRPO / RLOO / PPO on simulator reward from an SFT warm start; metrics.jsonl, TensorBoard,
    checkpoints; --resume continues a killed run exactly. Every RLConfig field is an option; given ones
    override the preset."""
    _launch(devices, out)
    from robosteer.config import apply
    from robosteer.rl.config import rl_preset
    from robosteer.rl.trainer import train_rl
    from robosteer.runs import PLACEMENT_FIELDS, read_config

    over = dict(overrides or {})
    if "memory" in over:
        over["memory"] = over["memory"].replace("-", "_")
    if resume and (out / "config.json").exists():  # where it runs may change; anything else must match
        cfg = apply(RLConfig(**read_config(out)), {k: v for k, v in over.items() if k in PLACEMENT_FIELDS})
    else:
        if planner and planner != "hf":
            raise RobosteerError(f"--planner {planner!r}: train takes --init ckpt:PATH, or --planner hf --model PATH")
        if planner and init:
            raise RobosteerError("give --init (a checkpoint) or --planner hf --model PATH, not both")
        base = rl_preset(preset_)
        cfg = apply(base, {**over, "init": init, "task": task,
                           "hf": _hf_settings(planner, model, hf) if planner else {}})

    def info(m: dict) -> str:
        text = (f"reward {m['reward_mean']:.3f}±{m['reward_std']:.3f} success {m['success']:.2f} "
                f"kept {m['groups_kept']}/{m['groups_drawn']} stepped {m['cum_optimizer_steps']}")
        if "eval/success" in m:
            text += f" | val success {m['eval/success']:.3f}"
        return text

    res = _train_with_progress(cfg.algo, cfg.steps, info, lambda p: train_rl(cfg, out, resume=resume, progress=p),
                               log_every_step=True)
    _say(f"{out}: step {res['step']} in {res['wall_s']:.0f}s; checkpoint {out / 'last'}")


@app.command()
def probe(
    planner: str = typer.Option(..., "--planner", help="ckpt:runs/NAME/last, hf (with --model), oracle, memoryless."),
    model: Optional[str] = typer.Option(None, "--model", help="With --planner hf: a local Qwen2.5-VL / Qwen3-VL folder."),
    hf: Optional[list[str]] = typer.Option(None, "--hf", help="With --planner hf: a setting KEY=VALUE (HFConfig: "
                                                                 "lora_rank, image_size, ...), repeatable."),
    task: str = typer.Option("ButtonUnmaskSwap", "--task"),
    episodes: int = typer.Option(12, "--episodes"),
    shift: float = typer.Option(32.0, "--shift", help="Pixels each emitted coordinate is moved by."),
    split: str = typer.Option("test", "--split"),
    seeds: Optional[str] = typer.Option(None, "--seeds"),
    difficulty: Optional[str] = typer.Option(None, "--difficulty"),
    memory: str = typer.Option("standard", "--memory"),
    json_path: Optional[Path] = typer.Option(None, "--json"),
) -> None:
    """Planner vs oracle ceiling vs shifted-coordinate control on the same held-out seeds (the memory-planner paper's table 7)."""
    from robosteer.envs.registry import get_task, parse_seed_range, split_seeds
    from robosteer.eval.evaluator import write_json
    from robosteer.eval.probe import probe as run_probe
    from robosteer.memory.window import MemoryMode
    from robosteer.rollout import RolloutConfig

    diff = get_task(task).check_difficulty(difficulty)
    if shift < 0:
        raise RobosteerError(f"--shift must be >= 0, got {shift}")
    seed_list = parse_seed_range(seeds) if seeds else split_seeds(split, episodes)
    out = _out_path(json_path)
    pl = _make_planner(planner, model, hf)
    res = run_probe(task, pl, seed_list, shift, "custom" if seeds else split, diff,
                    RolloutConfig(memory=MemoryMode.parse(memory)), planner_name="planner")
    table = Table(title=f"probe {task} seeds {res['seeds']}")
    for col in ("policy", "episodes (valid)", "success", "95% CI", "mean progress", "% of ceiling"):
        table.add_column(col)
    for r in res["table"]:
        lo, hi = r["success_ci95"]
        table.add_row(r["policy"], f"{r['episodes']} ({r['valid_episodes']})", f"{r['success_rate']:.3f}",
                      f"[{lo:.3f}, {hi:.3f}]", f"{r['mean_progress']:.3f}", f"{r['pct_of_ceiling']:.0f}%")
    console.print(table)
    h = res["head_to_head"]
    console.print(f"planner vs shifted: +{res['progress_gain_over_shifted']:.3f} progress; planner won "
                  f"{h['planner_wins']} of {h['decided']} decided episodes ({h['ties']} ties)")
    if out is not None:
        write_json(out, res)
        console.print(f"wrote {out}")
