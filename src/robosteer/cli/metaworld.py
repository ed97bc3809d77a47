"""robosteer metaworld: MetaWorld v3 runs."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from robosteer.cli.common import _out_path, console, mw_app
from robosteer.progress import Bar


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
    with Bar(len(names) * len(cams) * seeds, "metaworld", "ep", terminal=console.is_terminal) as bar:
        res = evaluate_grid(names, cams, list(range(seeds)), image_size, render, progress=bar.update)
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
