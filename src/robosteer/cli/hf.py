"""robosteer hf: the Qwen-VL + LoRA planner backend's helpers."""

from __future__ import annotations

from pathlib import Path

import typer

from robosteer.cli.common import console, hf_app
from robosteer.errors import RobosteerError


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
