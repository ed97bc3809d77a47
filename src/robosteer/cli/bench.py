"""robosteer bench: throughput benchmarks."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import typer

from robosteer.cli.common import _out_path, bench_app


@bench_app.command("env")
def bench_env(
    json_path: Path = typer.Option(Path("benchmarks/results/env.json"), "--json"),
    episodes: int = typer.Option(64, "--episodes", min=1),
    seconds: float = typer.Option(5.0, "--seconds", min=0.1, help="Time budget per measurement."),
    maniskill: bool = typer.Option(True, "--maniskill/--no-maniskill", help="Also time ManiSkill3 if installed."),
    simulators: bool = typer.Option(True, "--simulators/--no-simulators",
                                    help="Also time ManiSkill3, MetaWorld and LIBERO where installed."),
    procs: int = typer.Option(0, "--procs", min=0, help="ManiSkill3 episodes in this many env worker processes "
                                                       "against one process (0: the cores available)."),
) -> None:
    """Env-steps/s of MemTable (64 vectorized episodes and one, every task; one pinned core, the planner's
    frames rendered) beside the real simulators, in one run; JSON out."""
    out = _out_path(json_path)
    # its own process: it pins one core and sets the BLAS thread counts before numpy loads
    cmd = [sys.executable, "-m", "robosteer.bench.env", "--json", str(out), "--episodes", str(episodes),
           "--seconds", str(seconds), "--procs", str(procs)] + ([] if maniskill else ["--no-maniskill"]) + \
        ([] if simulators else ["--no-simulators"])
    raise typer.Exit(subprocess.call(cmd))
