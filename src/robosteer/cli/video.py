"""robosteer video: the frozen video-diffusion planner and its samplers."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

import typer
from rich.table import Table

from robosteer.cli.common import DEVICES_HELP, _launch, _out_path, _say, _train_with_progress, console, video_app
from robosteer.config import config_options
from robosteer.diffusion.config import VideoTrainConfig
from robosteer.errors import RobosteerError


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
