"""robosteer sft: build an oracle dataset, train a planner on it."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from robosteer.cli.common import (DEVICES_HELP, _hf_settings, _launch, _say, _train_with_progress, console,
                                  sft_app)
from robosteer.config import config_options
from robosteer.errors import RobosteerError
from robosteer.progress import Bar
from robosteer.sft.config import SFTConfig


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
    procs: int = typer.Option(0, "--procs", min=0, help="Run the oracle's envs in N worker processes (0: here; "
                                                       "the same dataset)."),
) -> None:
    """Run the oracle on train seeds and write a versioned SFT dataset (rows.jsonl + frames.npz + manifest)."""
    from robosteer.sft.dataset import build_dataset

    from robosteer.envs.registry import resolve_tasks

    names = resolve_tasks(tasks_)
    if image_size not in (32, 64, 128, 256):
        raise RobosteerError(f"--image-size must divide 256 into a power of two (32, 64, 128, 256), got {image_size}")
    with Bar(len(names) * (episodes + val_episodes), "oracle episodes", "ep", terminal=console.is_terminal) as bar:
        man = build_dataset(out, tuple(names), episodes, val_episodes, difficulty, image_size, progress=bar.update,
                            swap_free=swap_free, procs=procs)
    c = man["counts"]
    console.print(f"wrote {out}: {c['train']['rows']} train rows ({c['train']['frames']} frames), "
                  f"{c['val']['rows']} val rows, {man['build_s']:.1f}s")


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
