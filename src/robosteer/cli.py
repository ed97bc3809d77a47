"""robosteer <command>: one entry point for tasks, evaluation, videos and benchmarks."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any, Callable, Optional

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from robosteer.config import config_options
from robosteer.diffusion.config import VideoTrainConfig
from robosteer.errors import RobosteerError
from robosteer.rl.config import RLConfig
from robosteer.sft.config import SFTConfig
from robosteer.vla.config import BCConfig, VLATrainConfig

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Train the small things that steer a frozen robot policy, and measure whether they help.")
sft_app = typer.Typer(no_args_is_help=True, help="Oracle SFT: build a dataset, train a planner.")
mw_app = typer.Typer(no_args_is_help=True, help="MetaWorld v3 (needs the sims extra).")
hf_app = typer.Typer(no_args_is_help=True, help="The hf (Qwen-VL + LoRA) planner backend.")
bench_app = typer.Typer(no_args_is_help=True, help="Throughput benchmarks (JSON out; more programs in benchmarks/).")
vla_app = typer.Typer(no_args_is_help=True, help="The frozen token-action VLA on MemTable-Goal: build, clone, "
                                                  "evaluate, diagnose.")
video_app = typer.Typer(no_args_is_help=True, help="The frozen video-diffusion planner and its samplers: train, "
                                                    "generate, evaluate.")
for _sub, _name in ((sft_app, "sft"), (mw_app, "metaworld"), (hf_app, "hf"), (bench_app, "bench"), (vla_app, "vla"),
                    (video_app, "video")):
    app.add_typer(_sub, name=_name)
console = Console(width=None if sys.stdout.isatty() else 160)


def _oracle_stages(text: str) -> frozenset[str] | None:
    from robosteer.envs.memtable.spec import VERBS
    from robosteer.registry import did_you_mean

    if text.strip().lower() == "task":
        return None  # each task's default
    if text.strip().lower() in ("", "none"):
        return frozenset()
    out = set()
    for v in (p.strip() for p in text.split(",")):
        if v not in VERBS:
            raise RobosteerError(f"unknown stage verb {v!r} in --oracle-stages{did_you_mean(v, list(VERBS))}")
        out.add(v)
    return frozenset(out)


def _out_path(path: Optional[Path], suffix: str | None = None, flag: str = "--json") -> Optional[Path]:
    if path is None:
        return None
    if path.exists() and path.is_dir():
        raise RobosteerError(f"{flag} {path} is a directory; give a file path")
    if suffix and path.suffix.lower() != suffix:
        raise RobosteerError(f"{flag} {path} must end in {suffix}")
    parent = path.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir() or not (parent.stat().st_mode & 0o222):
        raise RobosteerError(f"cannot write {flag} {path}: {parent} is not a writable directory")
    return path


@app.command()
def tasks() -> None:
    """List tasks with their suite and difficulties."""
    from robosteer.envs.registry import TASKS, get_task

    table = Table(title="MemTable tasks")
    for col in ("task", "suite", "difficulties", "default", "stages (default difficulty)"):
        table.add_column(col)
    for name in TASKS:
        t = get_task(name)
        spec = t.spec(0)
        table.add_row(name, t.suite, ", ".join(t.difficulties), t.default_difficulty,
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
    pl = _make_planner(planner, model, hf)
    if actor != "grounded" and not actor.startswith(("ws://", "wss://")):
        raise RobosteerError(f"--actor must be 'grounded' or a ws:// URL, got {actor!r}")
    cfg = RolloutConfig(memory=MemoryMode.parse(memory), oracle_stages=_oracle_stages(oracle_stages),
                        actor="" if actor == "grounded" else actor, workers=ray_workers)
    out = _out_path(json_path)
    rows = []
    with Progress(TextColumn(f"eval {task} / {planner}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=console, transient=True, disable=not console.is_terminal) as bar:
        job = bar.add_task("episodes", total=len(seed_list) * len(tasks))
        for t in tasks:
            spec = EvalSpec(t, planner, seed_list, split_name, diffs[t], batch_size)
            rows.append(evaluate(spec, pl, cfg, progress=lambda k: bar.advance(job, k)))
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
    preset: str = typer.Option("default", "--preset",
                               help="memory: quick (about 3 min, CI) | default (at most 20 min) | lite (all SFT "
                                    "data, about 23 min) | study (GRPO at 16 groups a step from SFT step 1,000: "
                                    "hours). prompt: quick (about 3 min) | default (at most 25 min). guidance: quick | default"),
    out: Optional[Path] = typer.Option(None, "--out", help="Study folder (a rerun resumes it; default "
                                                           "runs/demo, runs/demo-prompt or runs/demo-guidance)."),
    threads: int = typer.Option(0, "--threads", min=0, help="torch threads (0: torch's default)."),
    workers: int = typer.Option(0, "--workers", min=0,
                                help="memory study: processes that train and evaluate the GRPO conditions side "
                                     "by side (0: one per CPU core, at most 4; 1: all in this process)."),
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
    from robosteer.study.report import wall_text

    study = run_study(preset, out, log=lambda m: console.print(m, markup=False, highlight=False), threads=threads,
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




@sft_app.command("build")
def sft_build(
    out: Path = typer.Option(..., "--out", help="New dataset folder."),
    tasks_: str = typer.Option("suite:permanence", "--tasks", help="Comma-separated tasks or suite:NAME."),
    episodes: int = typer.Option(2000, "--episodes", help="Oracle episodes per task (train seeds)."),
    val_episodes: int = typer.Option(32, "--val-episodes", help="Oracle episodes per task (val seeds)."),
    difficulty: Optional[str] = typer.Option(None, "--difficulty"),
    image_size: int = typer.Option(64, "--image-size", help="Frames are pooled to this size."),
    swap_free: float = typer.Option(0.5, "--swap-free", help="Curriculum: fraction of training episodes of "
                                    "swap tasks run with the swaps replaced by waits (validation untouched)."),
) -> None:
    """Run the oracle on train seeds and write a versioned SFT dataset (rows.jsonl + frames.npz + manifest)."""
    from robosteer.sft.dataset import build_dataset

    from robosteer.envs.registry import resolve_tasks

    names = resolve_tasks(tasks_)
    if image_size not in (32, 64, 128, 256):
        raise RobosteerError(f"--image-size must divide 256 into a power of two (32, 64, 128, 256), got {image_size}")
    with Progress(TextColumn("oracle episodes"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=console, transient=True, disable=not console.is_terminal) as bar:
        job = bar.add_task("ep", total=len(names) * (episodes + val_episodes))
        man = build_dataset(out, tuple(names), episodes, val_episodes, difficulty, image_size,
                            progress=lambda k: bar.advance(job, k), swap_free=swap_free)
    c = man["counts"]
    console.print(f"wrote {out}: {c['train']['rows']} train rows ({c['train']['frames']} frames), "
                  f"{c['val']['rows']} val rows, {man['build_s']:.1f}s")


DEVICES_HELP = ("Processes to train with (torchrun on this host: gloo on CPU, one GPU each with --device cuda); "
                "the global batch stays the same. See docs/distributed.md.")


def _launch(devices: int, out: Path) -> None:
    """``--devices N`` (N > 1) outside torchrun: run this same command in N processes and exit with their code."""
    from robosteer import dist

    if devices != 1 and dist.env_size() == 1:  # dist.launch refuses N < 1
        raise typer.Exit(dist.launch(devices, dist.strip_devices(sys.argv[1:]), out))


def _say(text: str) -> None:
    """Print on rank 0 only (every line once under torchrun)."""
    from robosteer import dist

    if dist.env_rank() == 0:
        console.print(text)


def _train_with_progress(label: str, total: int, info: Callable[[dict], str], run: Callable[[Any], dict],
                         log_every_step: bool = False) -> dict:
    """Run ``run(progress)`` under a progress bar whose text is ``info(metrics)``; off a terminal, each step's
    line (``log_every_step``) or the steps with validation metrics (``eval/...``) are printed instead. Under
    torchrun only rank 0 shows it."""
    from robosteer import dist

    if dist.env_rank() != 0:
        return run(None)
    with Progress(TextColumn(label), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  TextColumn("{task.fields[info]}"), console=console, disable=not console.is_terminal) as bar:
        job = bar.add_task("steps", total=total, info="")

        def on_step(step: int, m: dict) -> None:
            text = info(m)
            if not console.is_terminal and (log_every_step or any(k.startswith("eval/") for k in m)):
                console.print(f"step {step}: {text}")
            bar.update(job, completed=step, info=text)

        return run(on_step)


@sft_app.command("train")
@config_options(SFTConfig, skip=("threads", "eval_rows", "warmup", "weight_decay", "grad_clip"))
def sft_train(
    out: Path = typer.Option(..., "--out", help="Run folder, e.g. runs/sft."),
    preset_: str = typer.Option("default", "--preset",
                                help="quick | default | demo (robosteer.sft.config.SFT_PRESETS)"),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out from its last checkpoint."),
    tiny: Optional[list[str]] = typer.Option(None, "--tiny", help="Model setting KEY=VALUE (TinyConfig), repeatable."),
    model: Optional[str] = typer.Option(None, "--model", help="With --planner hf: a local Qwen2.5-VL / Qwen3-VL folder."),
    hf: Optional[list[str]] = typer.Option(None, "--hf", help="With --planner hf: a setting KEY=VALUE (HFConfig: "
                                                                 "lora_rank, image_size, ...), repeatable."),
    devices: int = typer.Option(1, "--devices", help=DEVICES_HELP),
    overrides: dict = None,
) -> None:
    """Train a planner (tiny, or hf + LoRA) on oracle rows; checkpoints, metrics.jsonl, TensorBoard; --resume
    continues. Every SFTConfig field is an option; given ones override the preset."""
    _launch(devices, out)
    from robosteer.config import apply, parse_overrides
    from robosteer.planners.tiny_config import TinyConfig
    from robosteer.runs import read_config
    from robosteer.sft.config import preset
    from robosteer.sft.trainer import train_sft

    over = dict(overrides or {})
    if over.get("lr") is not None and over["lr"] <= 0:
        raise RobosteerError(f"--lr must be > 0, got {over['lr']}")
    planner = over.get("planner", "tiny")
    if resume and (out / "config.json").exists():
        cfg = apply(SFTConfig.from_dict(read_config(out)), {k: v for k, v in over.items() if k in ("steps", "device")})
    else:
        cfg = preset(preset_, **over, tiny=parse_overrides(TinyConfig, tiny, "--tiny"),
                     hf=_hf_settings(planner, model, hf))

    def info(m: dict) -> str:
        text = f"loss {m['train/loss']:.3f} acc {m['train/token_acc']:.3f}"
        if "eval/coord_err_px" in m:
            text += f" | val coord err {m['eval/coord_err_px']:.1f}px jaccard {m['eval/keyframe_jaccard']:.2f}"
        return text

    res = _train_with_progress("sft", cfg.steps, info, lambda p: train_sft(cfg, out, resume=resume, progress=p))
    _say(f"{out}: step {res['step']} in {res['wall_s']:.0f}s; checkpoint {out / 'last'}")


def _hf_settings(planner: str, model: Optional[str], items: Optional[list[str]]) -> dict:
    """HFConfig fields from ``--model`` and ``--hf KEY=VALUE`` (types from the dataclass; lists comma-separated)."""
    from robosteer.config import parse_overrides
    from robosteer.planners.hf.config import HFConfig

    if planner != "hf":
        if model or items:
            raise RobosteerError("--model and --hf go with --planner hf")
        return {}
    if not model:
        raise RobosteerError("--planner hf needs --model PATH (a local Qwen2.5-VL / Qwen3-VL folder; "
                             "`robosteer hf tiny-model --out DIR` writes a small random one)")
    out = {"model": model, **parse_overrides(HFConfig, items, "--hf", exclude=("model",))}
    HFConfig.from_dict(out)  # range checks, one line
    return out


def _make_planner(name: str, model: Optional[str], items: Optional[list[str]]) -> Any:
    from robosteer.planners import make_planner

    settings = _hf_settings(name, model, items)
    return make_planner(name, **settings) if name == "hf" else make_planner(name)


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




@mw_app.command("grid")
def metaworld_grid(
    tasks_: str = typer.Option("button-press-v3,door-open-v3,assembly-v3", "--tasks", help="Comma list."),
    cameras: str = typer.Option("corner,corner2,corner3", "--cameras"),
    seeds: int = typer.Option(25, "--seeds", min=1, help="Seeds 0..N-1 per task and camera."),
    image_size: int = typer.Option(128, "--image-size", min=16),
    render: bool = typer.Option(True, "--render/--no-render", help="Render every step (as a planner would see)."),
    json_path: Optional[Path] = typer.Option(None, "--json"),
) -> None:
    """The scripted experts over tasks x cameras x seeds (the grid of Lightweight Adaptation of Pretrained Robot Manipulation Systems): success per task."""
    from robosteer.envs.metaworld import evaluate_grid
    from robosteer.eval.evaluator import write_json

    names = [t for t in tasks_.split(",") if t]
    cams = tuple(c for c in cameras.split(",") if c)
    out = _out_path(json_path)
    with Progress(console=console, transient=True) as bar:
        job = bar.add_task("metaworld", total=len(names) * len(cams) * seeds)
        res = evaluate_grid(names, cams, list(range(seeds)), image_size, render,
                            progress=lambda n: bar.advance(job, n))
    table = Table(title=f"MetaWorld experts, cameras {','.join(cams)}, seeds 0-{seeds - 1}")
    for col in ("task", "episodes", "success", "95% CI"):
        table.add_column(col)
    for t, r in res["tasks"].items():
        lo, hi = r["success_ci95"]
        table.add_row(t, str(r["episodes"]), f"{r['success_rate']:.3f}", f"[{lo:.3f}, {hi:.3f}]")
    console.print(table)
    console.print(f"{sum(r['episodes'] for r in res['tasks'].values())} episodes in {res['wall_s']:.0f}s")
    if out:
        write_json(out, res)
        console.print(f"wrote {out}")




@hf_app.command("tiny-model")
def hf_tiny_model(
    out: Path = typer.Option(..., "--out", help="Folder to write (loads with --planner hf --model OUT)."),
    arch: str = typer.Option("qwen2.5-vl", "--arch", help="qwen2.5-vl | qwen3-vl"),
    seed: int = typer.Option(0, "--seed"),
    hidden: int = typer.Option(64, "--hidden", min=16, help="Text width (multiple of 16)."),
    layers: int = typer.Option(2, "--layers", min=1),
) -> None:
    """Write a random-weight Qwen-VL checkpoint with a locally trained tokenizer (tests, first contact)."""
    from robosteer.planners.hf.tiny import build_tiny_model

    if hidden % 16:
        raise RobosteerError(f"--hidden must be a multiple of 16, got {hidden}")
    if (out / "config.json").exists():
        raise RobosteerError(f"{out} already holds a checkpoint; choose a new --out")
    path = build_tiny_model(out, arch, seed, hidden, layers)
    console.print(f"{arch} (random weights) written to {path}; try: robosteer eval --planner hf --model {path} "
                  f"--hf image_size=64 --task ButtonUnmask --episodes 4")


def _goal_tasks(text: str, suite: Any = None) -> list[int]:
    from robosteer.envs.suites import MEMTABLE

    return (suite or MEMTABLE).parse_tasks(text)


def _goal_states(text: str, suite: Any = None) -> list[int]:
    from robosteer.envs.registry import parse_seed_range
    from robosteer.envs.suites import MEMTABLE

    check_state = (suite or MEMTABLE).check_state

    try:
        ranges = [parse_seed_range(part) for part in text.split(",")]
    except RobosteerError:
        raise RobosteerError(f"bad --states {text!r}: expected A-B or A, comma-separated (e.g. 0-49 or 0-9,20)") from None
    return [check_state(s) for r in ranges for s in r]


def _print_vla_eval(res: dict) -> None:
    table = Table(title=f"{res.get('policy', 'policy')}: {res['episodes']} episodes")
    for col in ("id", "task", "SR", "95% CI", "episodes"):
        table.add_column(col)
    for r in sorted(res["tasks"], key=lambda r: -r["rate"]):
        table.add_row(str(r["id"]), r["instruction"], f"{r['rate']:.0%}", f"[{r['ci95'][0]:.2f}, {r['ci95'][1]:.2f}]",
                      str(r["episodes"]))
    table.add_row("", "overall", f"{res['rate']:.1%}", f"[{res['ci95'][0]:.3f}, {res['ci95'][1]:.3f}]",
                  str(res["episodes"]))
    console.print(table)


def _load_policy(policy: Path, soft_prompt: Optional[Path], prefix: Optional[Path], trust_remote_code: bool) -> Any:
    from robosteer.vla.policy import VLAPolicy

    if soft_prompt is not None and prefix is not None:
        raise RobosteerError("give --soft-prompt or --prefix, not both")
    pol = VLAPolicy.load(policy, trust_remote_code=trust_remote_code)
    if soft_prompt is not None or prefix is not None:
        from robosteer.vla.modules import load_module

        load_module(soft_prompt or prefix, pol)
    return pol


@vla_app.command("tiny")
def vla_tiny(
    out: Path = typer.Option(..., "--out", help="Folder to write (a random-weight policy; `vla bc` trains one)."),
    hidden: int = typer.Option(64, "--hidden", min=8),
    layers: int = typer.Option(2, "--layers", min=1),
    seed: int = typer.Option(0, "--seed"),
) -> None:
    """Write the embedded VLA with random weights: Llama + patch encoder, tokenizer, action statistics."""
    from robosteer.envs.memtable.goal import GOAL_TASKS
    from robosteer.vla.action_tokenizer import ActionStats
    from robosteer.vla.policy import TinyVLASpec, VLAPolicy, build_tiny_vla

    if (out / "config.json").exists():
        raise RobosteerError(f"{out} already holds a policy; choose a new --out")
    model, tok = build_tiny_vla([t.instruction for t in GOAL_TASKS], TinyVLASpec(hidden=hidden, layers=layers), seed)
    VLAPolicy(model, tok, ActionStats([-1.0, -1.0, 0.0], [1.0, 1.0, 1.0], [True, True, False])).save(out)
    console.print(f"tiny VLA (random weights, {sum(p.numel() for p in model.parameters()):,} parameters) written to "
                  f"{out}")


@vla_app.command("bc")
@config_options(BCConfig)
def vla_bc(
    out: Path = typer.Option(..., "--out", help="Policy folder to write (Hugging Face layout)."),
    overrides: dict = None,
) -> None:
    """Behaviour-clone the tiny VLA on expert demonstrations of a goal suite (MemTable-Goal, or MetaWorld tasks
    with --suite metaworld; training states), save it frozen, and write its per-task table on the 50
    evaluation states (tasks.md, eval.json)."""
    from robosteer.vla.bc import train_bc

    cfg = BCConfig(**{k: v for k, v in (overrides or {}).items() if v is not None})
    info = train_bc(cfg, out, progress=console.is_terminal)
    nll = ", ".join(f"{v:.2f}" for v in info["heldout_nll_per_dim"])
    console.print(f"{out}: {info['demos']} demonstrations, loss {info['final_loss']:.3f}, held-out NLL per action "
                  f"dimension [{nll}] nats, {info['train_seconds']:.0f}s")
    if "eval" in info:
        console.print((out / "tasks.md").read_text())


@vla_app.command("train")
@config_options(VLATrainConfig, skip=("policy", "threads", "device"),
                flags={"k": ("--k", "-k"), "rollouts": ("--rollouts", "-n")})
def vla_train(
    out: Path = typer.Option(..., "--out", help="Run folder, e.g. runs/vla-prompt."),
    policy: Optional[Path] = typer.Option(None, "--policy", help="Frozen policy folder (`vla bc`)."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out from its last checkpoint."),
    threads: int = typer.Option(0, "--threads", min=0, help="Torch threads (0: torch's default)."),
    devices: int = typer.Option(1, "--devices", help=DEVICES_HELP),
    overrides: dict = None,
) -> None:
    """GRPO with binary reward on a soft prompt or an attention prefix of a frozen VLA (training states
    only); metrics.jsonl, checkpoints, exact --resume. Every VLATrainConfig field is an option."""
    _launch(devices, out)
    from robosteer.config import apply
    from robosteer.runs import read_config
    from robosteer.vla.trainer import PLACEMENT, train_vla

    over = {k: v for k, v in (overrides or {}).items() if v is not None}
    if resume and (out / "config.json").exists():
        cfg = apply(VLATrainConfig(**read_config(out)), {k: v for k, v in over.items() if k in PLACEMENT})
        cfg.threads = threads
    else:
        if policy is None:
            raise RobosteerError("--policy is required (a folder written by `robosteer vla bc`)")
        over = {**over, "module": over.get("module", "soft_prompt").replace("-", "_")}
        cfg = apply(VLATrainConfig(), {**over, "policy": str(policy), "threads": threads})
    cfg.check()

    def info(m: dict) -> str:
        return (f"train SR {m['train_success']:.2f} kept {m['groups_kept']} groups, {m['episodes_drawn']} drawn, "
                f"|g| {m['grad_norm']:.3g}" + (f" | eval SR {m['eval/rate']:.2f}" if "eval/rate" in m else ""))

    res = _train_with_progress(f"vla {cfg.module}", cfg.steps, info,
                               lambda p: train_vla(cfg, out, resume=resume, progress=p), log_every_step=True)
    _say(f"{out}: step {res['step']} in {res['wall_s']:.0f}s; module {out / 'last'}")


@vla_app.command("eval")
def vla_eval(
    policy: Path = typer.Option(..., "--policy", help="Policy folder (`vla bc`, `vla tiny`, or one with its own modeling code)."),
    soft_prompt: Optional[Path] = typer.Option(None, "--soft-prompt", help="A trained soft prompt to attach."),
    prefix: Optional[Path] = typer.Option(None, "--prefix", help="A trained attention prefix to attach."),
    tasks_: str = typer.Option("all", "--tasks", help="Goal tasks: all, or ids / names, comma-separated."),
    states: str = typer.Option("0-49", "--states", help="Initial states (0-49 are the evaluation states)."),
    trials: int = typer.Option(1, "--trials", min=1, help="Trials per state (each its own seed)."),
    temperature: float = typer.Option(1.0, "--temperature", min=0.0, help="Sampling temperature (0: greedy)."),
    trust_remote_code: bool = typer.Option(False, "--trust-remote-code", help="Run a checkpoint's own modeling code."),
    json_path: Optional[Path] = typer.Option(None, "--json", help="Write per-episode outcomes (for `robosteer compare`)."),
) -> None:
    """Success per task with Wilson intervals over tasks x states x trials; --json pairs with `robosteer compare`."""
    from robosteer.vla.evaluate import evaluate_policy, write_eval

    from robosteer.envs.suites import suite_of

    out = _out_path(json_path, ".json")
    suite = suite_of(policy)
    task_ids, state_ids = _goal_tasks(tasks_, suite), _goal_states(states, suite)
    pol = _load_policy(policy, soft_prompt, prefix, trust_remote_code)
    res = evaluate_policy(pol, task_ids, state_ids, trials, sample=temperature > 0, temperature=temperature,
                          progress=console.is_terminal, suite=suite)
    res["policy"] = str(policy) + (f" + {soft_prompt or prefix}" if (soft_prompt or prefix) else "")
    res["planner"] = res["policy"]
    _print_vla_eval(res)
    if out is not None:
        write_eval(res, out)
        console.print(f"wrote {out}")


@vla_app.command("states")
def vla_states(
    policy: Path = typer.Option(..., "--policy", help="Policy folder."),
    task: str = typer.Option(..., "--task", help="One goal task (id or name)."),
    states: int = typer.Option(50, "--states", min=1, help="How many states (the first N of the split)."),
    split: str = typer.Option("eval", "--split", help="eval: evaluation states 0..N-1; train: training states "
                                                    "(what a curriculum must read)."),
    trials: int = typer.Option(10, "--trials", min=2, help="Trials per state."),
    batch_rollouts: int = typer.Option(8, "--batch", min=1, help="Rollouts per GRPO batch, for the chance spread."),
    temperature: float = typer.Option(1.0, "--temperature", min=0.0),
    soft_prompt: Optional[Path] = typer.Option(None, "--soft-prompt"),
    prefix: Optional[Path] = typer.Option(None, "--prefix"),
    trust_remote_code: bool = typer.Option(False, "--trust-remote-code"),
    out: Path = typer.Option(Path("runs/states"), "--out", help="Folder for states.json and the bar plot."),
) -> None:
    """The initial-state variance diagnostic: per-state success (Wilson), the share of reward variance the
    state explains (ICC), and how far an N-rollout batch's success moves by which states it drew."""
    from robosteer.vla.states import write_state_diagnostic
    from robosteer.envs.suites import suite_of

    suite = suite_of(policy)
    t = _goal_tasks(task, suite)
    if len(t) != 1:
        raise RobosteerError("--task takes one goal task")
    if split not in ("eval", "train"):
        raise RobosteerError(f"unknown --split {split!r}; choose eval or train")
    if split == "eval" and states > suite.n_eval_states:
        raise RobosteerError(f"--states {states}: there are {suite.n_eval_states} evaluation states")
    ids = list(range(states)) if split == "eval" else [suite.check_state(suite.train_start + i) for i in range(states)]
    pol = _load_policy(policy, soft_prompt, prefix, trust_remote_code)
    res = write_state_diagnostic(pol, t[0], ids, trials, batch_rollouts, temperature, out,
                                 progress=console.is_terminal, suite=suite)
    v, s = res["variance"], res["batch_spread"]
    console.print(f"{res['task']}: SR {res['rate']:.1%} over {res['episodes']} episodes; per-state SR "
                  f"{res['state_min']:.0%}..{res['state_max']:.0%}; ICC {v['icc']:.2f}; a batch of "
                  f"{batch_rollouts} rollouts moves {s['p05']:.0%}..{s['p95']:.0%} by the states drawn alone")
    console.print(f"wrote {out / 'states.json'} and {out / 'states.png'}")


@app.command("serve-actor")
def serve_actor(
    actor: str = typer.Option("grounded", "--actor", help="Registered actor to serve (grounded)."),
    host: str = typer.Option("127.0.0.1", "--host", help="Bind address (127.0.0.1: this machine only)."),
    port: int = typer.Option(8000, "--port", min=0, max=65535),
    api_key: Optional[str] = typer.Option(None, "--api-key", help="Require 'Authorization: Api-Key KEY'."),
    max_message_mb: float = typer.Option(16.0, "--max-message-mb", min=0.001),
) -> None:
    """Serve an actor over the openpi policy-server protocol (websocket + msgpack arrays, never pickle)."""
    from robosteer.actors.server import ActorServer

    srv = ActorServer(actor, host, port, api_key, int(max_message_mb * (1 << 20)))
    console.print(f"serving actor {actor!r} on ws://{host}:{port} (Ctrl-C stops)")
    try:
        srv.serve_forever()
    except OSError as e:  # the port is taken, or the address is not this machine's
        raise RobosteerError(f"cannot serve on {host}:{port}: {e.strerror or e}") from None
    except KeyboardInterrupt:
        pass


@bench_app.command("env")
def bench_env(
    json_path: Path = typer.Option(Path("benchmarks/results/env.json"), "--json"),
    episodes: int = typer.Option(64, "--episodes", min=1),
    seconds: float = typer.Option(5.0, "--seconds", min=0.1, help="Time budget per measurement."),
    maniskill: bool = typer.Option(True, "--maniskill/--no-maniskill", help="Also time ManiSkill3 if installed."),
    simulators: bool = typer.Option(True, "--simulators/--no-simulators",
                                    help="Also time ManiSkill3, MetaWorld and LIBERO where installed."),
) -> None:
    """Env-steps/s of MemTable (64 vectorized episodes and one, every task; one pinned core, the planner's
    frames rendered) beside the real simulators, in one run; JSON out."""
    out = _out_path(json_path)
    # its own process: it pins one core and sets the BLAS thread counts before numpy loads
    cmd = [sys.executable, "-m", "robosteer.bench.env", "--json", str(out), "--episodes", str(episodes),
           "--seconds", str(seconds)] + ([] if maniskill else ["--no-maniskill"]) + \
        ([] if simulators else ["--no-simulators"])
    raise typer.Exit(subprocess.call(cmd))



@video_app.command("train")
@config_options(VideoTrainConfig, skip=("threads", "device"))
def video_train(
    out: Path = typer.Option(..., "--out", help="Run folder, e.g. runs/video."),
    preset_: str = typer.Option("default", "--preset", help="quick | default | gpu (robosteer.diffusion.config)"),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out from its last checkpoint."),
    threads: int = typer.Option(0, "--threads", min=0, help="Torch threads (0: torch's default)."),
    device: Optional[str] = typer.Option(None, "--device", help="cpu | cuda | auto (default: the preset's)."),
    devices: int = typer.Option(1, "--devices", help=DEVICES_HELP),
    overrides: dict = None,
) -> None:
    """Train the video planner on expert videos (MemTable-Goal, or MetaWorld's scripted experts on three
    cameras with --env metaworld); metrics.jsonl, checkpoints, samples.png; --resume continues exactly. Every
    VideoTrainConfig field is an option; given ones override the preset."""
    _launch(devices, out)
    from robosteer.config import apply
    from robosteer.diffusion.config import video_preset
    from robosteer.diffusion.train import train_video
    from robosteer.runs import PLACEMENT_FIELDS, read_config

    over = {k: v for k, v in (overrides or {}).items() if v is not None}
    place = {"threads": threads, **({"device": device} if device else {})}
    if resume and (out / "config.json").exists():
        cfg = apply(VideoTrainConfig(**read_config(out)),
                    {**{k: v for k, v in over.items() if k in PLACEMENT_FIELDS}, **place})
    else:
        cfg = apply(video_preset(preset_), {**over, **place})

    def info(m: dict) -> str:
        text = f"v-loss {m['loss/v']:.4f}" + (f" align acc {m['train/align_acc']:.2f}" if "train/align_acc" in m else "")
        return text + (f" | val v-loss {m['eval/v_loss']:.4f}" if "eval/v_loss" in m else "")

    res = _train_with_progress("video", cfg.steps, info,
                               lambda p: train_video(cfg, out, resume=resume, progress=p,
                                                     show_collect=console.is_terminal))
    _say(f"{out}: step {res['step']} in {res['wall_s']:.0f}s; model {res['model']}")



def _write_result(res: dict, out: Optional[Path]) -> None:
    """An evaluation's JSON where ``--json`` asked for it (atomically), and a line saying so."""
    if out is not None:
        from robosteer.diffusion.evaluate import write_eval

        write_eval(res, out)
        console.print(f"wrote {out}")


def _sampler_spec(sampler: str, lam: float, rho: float, goal_embed: str, steps: int, cfg_scale: float) -> Any:
    from robosteer.diffusion.sample import SamplerSpec

    if goal_embed not in ("on", "off", "forward"):
        raise RobosteerError(f"--goal-embed must be on, off or forward, got {goal_embed!r}")
    place = "none" if goal_embed == "off" else ("forward" if goal_embed == "forward" or sampler == "ddim" else "backward")
    return SamplerSpec(sampler, lam=lam, rho=rho, goal_embed=place, steps=steps, cfg_scale=cfg_scale,
                       cfg_scale_flip=cfg_scale)


@video_app.command("eval")
def video_eval(
    model_: Optional[Path] = typer.Option(None, "--model", help="A video run folder (robosteer video train) or a "
                                                                 "model folder."),
    task: str = typer.Option("all", "--task", help="Tasks (ids / names, comma-separated; all = the model's)."),
    sampler: str = typer.Option("ddim", "--sampler", help="ddim | bidir | vibid"),
    lam: float = typer.Option(0.5, "--lam", help="bidir: weight of the forward pass, eq. 1 (1 = plain DDIM)."),
    rho: float = typer.Option(1.0, "--rho", help="bidir: re-noise scale, eq. 2."),
    goal: str = typer.Option("none", "--goal", help="sim | none | generator:MODULE:FUNCTION | command:CMD"),
    goal_embed: str = typer.Option("off", "--goal-embed", help="on (the goal pass: backward for bidir/vibid, forward "
                                                               "for ddim) | off | forward (the forward-only ablation)."),
    replan: str = typer.Option("none", "--replan", help="none (one video, NR) | full (replan on stall, at most 5)."),
    steps: int = typer.Option(10, "--steps", min=1, help="DDIM sampling steps."),
    cfg_scale: float = typer.Option(1.0, "--cfg-scale", help="vibid: classifier-free guidance scale."),
    episodes: int = typer.Option(50, "--episodes", min=1, help="Evaluation states per task (the first N of 0..49)."),
    seeds: Optional[str] = typer.Option(None, "--seeds", help="Evaluation states A-B (inclusive); overrides --episodes."),
    chains: int = typer.Option(0, "--chains", min=0, help="Evaluate on the first N chains of up to 5 tasks instead "
                                                         "(avg_seq_len, CALVIN's metric); --task is ignored."),
    cameras: str = typer.Option("corner,corner2,corner3", "--cameras", help="MetaWorld: cameras of the grid."),
    expert_video: bool = typer.Option(False, "--expert-video", help="MetaWorld: the scripted expert's own video "
                                      "instead of a model's (the video-to-action's ceiling; --task names the tasks)."),
    max_steps: int = typer.Option(500, "--max-steps", min=1, help="MetaWorld: step budget of an episode."),
    threads: int = typer.Option(0, "--threads", min=0, help="Torch threads (0: torch's default)."),
    json_path: Optional[Path] = typer.Option(None, "--json", help="Write the result here (robosteer compare pairs two)."),
) -> None:
    """Evaluate a frozen video planner under a sampler: held-out MemTable-Goal states (or chains of tasks,
    --chains N), or a MetaWorld model on tasks x cameras x seeds 0..24 (AVDC's video-to-action). Per-task (and
    per-camera) success with Wilson intervals, valid plans, per-episode outcomes (JSON)."""
    import torch

    from robosteer.diffusion.evaluate import evaluate_video
    from robosteer.diffusion.model import VideoPlanner, resolve_model
    from robosteer.envs.registry import parse_seed_range
    from robosteer.envs.suites import get_suite

    spec = _sampler_spec(sampler, lam, rho, goal_embed, steps, cfg_scale)
    out = _out_path(json_path)
    if threads:
        torch.set_num_threads(threads)
    if model_ is None and not expert_video:
        raise RobosteerError("give --model (a video run or model folder), or --expert-video on MetaWorld")
    path = resolve_model(model_) if model_ is not None else None
    model = VideoPlanner.load(path) if path is not None else None
    if expert_video or model.spec.env == "metaworld":
        from robosteer.diffusion.config import METAWORLD_VIDEO_TASKS
        from robosteer.diffusion.evaluate import evaluate_video_metaworld

        if task.strip().lower() in ("", "all"):
            names = list(model.spec.tasks) if model is not None else list(METAWORLD_VIDEO_TASKS)
        else:
            names = [t.strip() for t in task.split(",") if t.strip()]
        mw_seeds = parse_seed_range(seeds) if seeds is not None else list(range(min(episodes, 25)))
        cams = tuple(c.strip() for c in cameras.split(",") if c.strip())
        res = evaluate_video_metaworld(model, names, mw_seeds, spec, cameras=cams, goal=goal, replan=replan,
                                       max_steps=max_steps, progress=console.is_terminal, expert_video=expert_video)
        res["model"] = None if path is None else str(path)
        table = Table(title=f"{res['planner']} on MetaWorld, {res['episodes']} episodes, goal {goal}")
        for col in ("task", *cams, "all", "95% CI", "valid plans", "videos / episode"):
            table.add_column(col)
        for r in res["tasks"]:
            table.add_row(r["task"], *(f"{r['cameras'][c]['success']:.3f}" for c in cams), f"{r['success']:.3f}",
                          f"[{r['ci95'][0]:.3f}, {r['ci95'][1]:.3f}]", f"{r['valid_episodes']}/{r['episodes']}",
                          f"{r['mean_videos']:.2f}")
        console.print(table)
        _write_result(res, out)
        return
    if chains:
        from robosteer.diffusion.evaluate import evaluate_chains

        res = evaluate_chains(model, chains, spec, goal=goal, replan=replan, progress=console.is_terminal)
        res["model"] = str(path)
        lo, hi = res["avg_seq_len_ci95"]
        console.print(f"{res['planner']} on {res['chains']} chains: avg_seq_len {res['avg_seq_len']:.3f} "
                      f"[{lo:.3f}, {hi:.3f}]; at least k tasks: "
                      + ", ".join(f"{a['k']}: {a['share']:.2f}" for a in res["at_least"]))
        _write_result(res, out)
        return
    suite = get_suite("memtable")
    names = model.spec.tasks if task.strip().lower() in ("", "all") else [suite.task_names[t] for t in
                                                                           suite.parse_tasks(task)]
    tasks = [suite.task_id(n) for n in names]
    states = parse_seed_range(seeds) if seeds is not None else list(range(min(episodes, suite.n_eval_states)))
    res = evaluate_video(model, tasks, states, spec, goal=goal, replan=replan, progress=console.is_terminal)
    res["model"] = str(path)
    table = Table(title=f"{res['planner']} on {res['episodes']} episodes, goal {goal}")
    for col in ("task", "success", "95% CI", "valid plans", "videos / episode"):
        table.add_column(col)
    for r in res["tasks"]:
        table.add_row(r["task"], f"{r['success']:.3f}", f"[{r['ci95'][0]:.3f}, {r['ci95'][1]:.3f}]",
                      f"{r['valid_episodes']}/{r['episodes']}", f"{r['mean_videos']:.2f}")
    table.add_row("all", f"{res['success']:.3f}", f"[{res['ci95'][0]:.3f}, {res['ci95'][1]:.3f}]",
                  f"{res['valid_episodes']}/{res['episodes']}", "")
    console.print(table)
    _write_result(res, out)



@video_app.command("sweep")
def video_sweep(
    model_: Path = typer.Option(..., "--model", help="A video run folder (robosteer video train) or a model folder."),
    task: str = typer.Option("", "--task", help="Tasks (ids / names, comma-separated; default press_then_bin_red, "
                                                "MetaWorld button-press-v3)."),
    goal: str = typer.Option("sim", "--goal", help="sim | generator:MODULE:FUNCTION | command:CMD"),
    goal_embed: str = typer.Option("off", "--goal-embed", help="on (goal embedding in the backward pass) | off"),
    replan: str = typer.Option("none", "--replan", help="none | full"),
    lambdas: str = typer.Option("0.1,0.3,0.5,0.7,0.9", "--lambdas"),
    rhos: str = typer.Option("0.0,0.3,0.5,0.7,1.0", "--rhos"),
    steps: int = typer.Option(10, "--steps", min=1, help="DDIM sampling steps."),
    episodes: int = typer.Option(25, "--episodes", min=1, help="Evaluation states per task (the first N of 0..49; "
                                                                "MetaWorld: seeds, at most 25, per camera)."),
    selection: bool = typer.Option(False, "--selection", help="Sweep training states instead (MemTable: from its "
                                   "first training state; MetaWorld: seeds 50 on), to choose settings for an evaluation."),
    cameras: str = typer.Option("corner,corner2,corner3", "--cameras", help="MetaWorld: cameras of the sweep."),
    threads: int = typer.Option(0, "--threads", min=0),
    out: Path = typer.Option(Path("runs/video-sweep"), "--out", help="Folder for sweep.json, heatmap.png, lambda.png."),
) -> None:
    """Bidirectional DDIM over lambda x rho against plain DDIM on the same states: sweep.json (each cell with
    its paired p), a success heat map and the lambda curve at rho = 1."""
    import torch

    from robosteer.diffusion.model import VideoPlanner, resolve_model
    from robosteer.diffusion.sweep import best_cell, plot_sweep, run_sweep, write_sweep
    from robosteer.envs.suites import get_suite

    if goal_embed not in ("on", "off"):
        raise RobosteerError(f"--goal-embed must be on or off, got {goal_embed!r}")

    def floats(text: str, flag: str) -> tuple[float, ...]:
        try:
            vals = tuple(float(v) for v in text.split(",") if v.strip())
        except ValueError:
            raise RobosteerError(f"{flag} must be comma-separated numbers, got {text!r}") from None
        if not vals or any(not 0.0 <= v <= 1.0 for v in vals):
            raise RobosteerError(f"{flag} values must lie in [0, 1], got {text!r}")
        return vals

    lams, rs = floats(lambdas, "--lambdas"), floats(rhos, "--rhos")
    if threads:
        torch.set_num_threads(threads)
    model = VideoPlanner.load(resolve_model(model_))
    evaluate: Any = None
    if model.spec.env == "metaworld":
        from robosteer.diffusion.evaluate import evaluate_video_metaworld

        tasks = [t.strip() for t in task.split(",") if t.strip()] or ["button-press-v3"]
        first = 50 if selection else 0
        states = list(range(first, first + min(episodes, 25)))
        cams = tuple(c.strip() for c in cameras.split(",") if c.strip())

        def evaluate(spec, g):  # noqa: F811 (the sweep's evaluator for MetaWorld models)
            return evaluate_video_metaworld(model, tasks, states, spec, cameras=cams, goal=g, replan=replan,
                                            selection=selection)
    else:
        suite = get_suite("memtable")
        tasks = suite.parse_tasks(task or "press_then_bin_red")
        states = (list(range(suite.train_start, suite.train_start + episodes)) if selection
                  else list(range(min(episodes, suite.n_eval_states))))
    sw = run_sweep(model, tasks, states, goal=goal, goal_embed=goal_embed == "on", lambdas=lams, rhos=rs,
                   replan=replan, steps=steps, log=lambda m: console.print(m, markup=False, highlight=False),
                   selection=selection, evaluate=evaluate)
    write_sweep(sw, out)
    pngs = plot_sweep(sw, out, rho_curve=1.0 if 1.0 in rs else rs[-1])
    b = best_cell(sw)
    console.print(f"plain DDIM {sw['ddim']['success']:.3f}; best lambda {b['lam']:g} rho {b['rho']:g}: "
                  f"{b['success']:.3f} (paired p {b['p_mcnemar']:.2g}); wrote {out / 'sweep.json'}, "
                  + ", ".join(str(p) for p in pngs))


def main() -> None:
    from robosteer import dist

    try:
        app()
    except RobosteerError as e:
        line = dist.report(e)
        if line:
            print(line, file=sys.stderr)
        sys.exit(e.exit_code)
    finally:
        dist.shutdown()


if __name__ == "__main__":
    main()
