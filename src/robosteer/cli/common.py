"""What the command groups share: the typer apps, the console, option helpers, progress, the error handler."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any, Callable, Optional

import typer
from rich.console import Console

from robosteer.errors import RobosteerError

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
    """Run ``run(progress)`` under a progress bar (:class:`robosteer.progress.Bar`) whose text is
    ``info(metrics)``; off a terminal, each step's line (``log_every_step``) or the steps with validation metrics
    (``eval/...``) are printed instead, and a summary line at the end. Under torchrun only rank 0 shows it."""
    from robosteer import dist
    from robosteer.progress import Bar

    if dist.env_rank() != 0:
        return run(None)
    with Bar(total, label, "steps", terminal=console.is_terminal) as bar:

        def on_step(step: int, m: dict) -> None:
            text = info(m)
            if not console.is_terminal and (log_every_step or any(k.startswith("eval/") for k in m)):
                console.print(f"step {step}: {text}")
            bar.describe(text)
            bar.update(step - bar.done)

        return run(on_step)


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


def usage_line(e: Any) -> str:
    """One line for a usage error click or typer raised while parsing (an unknown option or command, a value
    out of an option's range or of the wrong type, a missing option): its message, with click's own
    suggestion where it has one, and where the help is."""
    ctx = getattr(e, "ctx", None)
    msg = " ".join(e.format_message().split())
    return f"error: {msg} (see '{ctx.command_path} --help')" if ctx is not None else f"error: {msg}"


def main() -> None:
    """Run the command line: every error, robosteer's own or a usage error of the parser, is one line on
    stderr with exit code 2 (robosteer's errors may carry another code)."""
    from robosteer import dist

    # the click typer raises (its own copy, typer._click, in typer >= 0.24; click itself before)
    click = sys.modules[typer.BadParameter.__module__]
    no_args = getattr(click, "NoArgsIsHelpError", ())
    try:
        code = app(standalone_mode=False)
        if isinstance(code, int) and code:  # typer.Exit(N) from a command (a launched run, a benchmark program)
            sys.exit(code)
    except no_args as e:  # a group run without a command: its help is already printed
        sys.exit(e.exit_code)
    except click.UsageError as e:
        print(usage_line(e), file=sys.stderr)
        sys.exit(2)
    except click.ClickException as e:
        print(f"error: {' '.join(e.format_message().split())}", file=sys.stderr)
        sys.exit(e.exit_code)
    except typer.Abort:
        print("Aborted!", file=sys.stderr)
        sys.exit(1)
    except RobosteerError as e:
        line = dist.report(e)
        if line:
            print(line, file=sys.stderr)
        sys.exit(e.exit_code)
    finally:
        dist.shutdown()
