"""Run folders, shared by every trainer (conventions of LeRobot and openpi)::

    runs/NAME/config.json                 the trainer's config (a resumed run must match it)
    runs/NAME/run.json                    how it was made: one entry per invocation (command line, commit,
                                          library versions, device, processes, threads, start and end)
    runs/NAME/metrics.jsonl               one JSON object per logged step
    runs/NAME/tb/                         TensorBoard events
    runs/NAME/checkpoints/000500/         a loadable planner + train_state.pt (optimizer, step, RNG state)
    runs/NAME/last -> checkpoints/000500  the newest checkpoint (``--planner ckpt:runs/NAME/last``)

Checkpoints are written to a temporary folder and renamed, and ``last`` is repointed atomically, so a run killed
at any moment leaves a loadable last checkpoint. A resumed run drops the metrics logged after that checkpoint;
the trainers recompute them identically.

Under torchrun (:mod:`robosteer.dist`) only rank 0 writes: on the other ranks the logger, the config writer
and the checkpoint writer do nothing, and every rank reads the same checkpoint to resume.
"""

from __future__ import annotations

import functools
import json
import math
import os
import platform
import shlex
import shutil
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any, Callable, Iterable

import torch

from robosteer import dist
from robosteer.errors import RobosteerError

# config fields that say where a run executes, not what it computes: they may change on resume
PLACEMENT_FIELDS = ("steps", "threads", "device", "workers", "procs")


class MetricsLogger:
    """Appends ``{"step": s, **metrics}`` to ``metrics.jsonl`` and the finite scalars to TensorBoard (when
    installed); on ranks other than 0, nothing."""

    def __init__(self, run: Path):
        self.run = run
        self.path = run / "metrics.jsonl"
        self.tb = None
        self.on = dist.world().main
        if not self.on:
            return
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(run / "tb"))
        except Exception:  # tensorboard not installed: JSONL only
            self.tb = None

    def log(self, step: int, metrics: dict[str, Any]) -> None:
        if not self.on:
            return
        with open(self.path, "a") as fh:
            fh.write(json.dumps({"step": step, **metrics}) + "\n")
        if self.tb is not None:
            for k, v in metrics.items():
                if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
                    self.tb.add_scalar(k, v, step)

    def close(self) -> None:
        """Flush TensorBoard and close this invocation's entry in ``run.json`` (:func:`record_end`)."""
        if self.tb is not None:
            self.tb.close()
        if self.on:
            record_end(self.run)


def resolve_device(name: str) -> torch.device:
    """``auto`` -> cuda when available, else cpu; anything else must name a usable torch device."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(name)
    except RuntimeError:
        raise RobosteerError(f"unknown device {name!r} (use auto, cpu, cuda or cuda:N)") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise RobosteerError(f"device {name!r} asked for but torch sees no CUDA device; use --device cpu (or auto, "
                             f"which picks CUDA where there is one)")
    return dev


def open_run(run: Path, resume: bool, threads: int = 0) -> None:
    """The checks every trainer makes before touching a run folder (one clear line on misuse)."""
    if threads:
        torch.set_num_threads(threads)
    if not resume and (run / "last").exists():
        raise RobosteerError(f"{run} already holds a run; pass --resume to continue it or choose a new --out")
    if resume and not (run / "last").exists():
        raise RobosteerError(f"nothing to resume in {run} (no {run / 'last'})")


def write_config(run: Path, cfg: Any, device: torch.device | None = None) -> None:
    """Write the config, and start this invocation's entry in ``run.json`` (:func:`record_start`)."""
    if dist.world().main:
        (run / "config.json").write_text(json.dumps(asdict(cfg), indent=2) + "\n")
        record_start(run, device)


# ------------------------------------------------------------------------------------------------ provenance
RUN_RECORD = "run.json"
# the libraries whose versions decide a figure (those installed are recorded)
LIBRARIES = ("torch", "numpy", "transformers", "peft", "tokenizers", "diffusers", "safetensors", "gymnasium",
             "mani_skill", "metaworld", "mujoco", "ray")


def command_line() -> str:
    """The command as the user typed it (``robosteer ...`` for the entry point and ``python -m robosteer``)."""
    argv = list(sys.argv)
    head = Path(argv[0]).name if argv else ""
    if head in ("robosteer", "__main__.py") or argv[0].endswith(os.path.join("robosteer", "__main__.py")):
        return shlex.join(["robosteer", *argv[1:]])
    return shlex.join([sys.executable, *argv])


@functools.lru_cache(maxsize=1)
def git_state() -> dict[str, Any] | None:
    """The commit of the checkout robosteer runs from and whether its tracked files differ from it (None when
    robosteer is not running from a git checkout, or git is missing). Read once per process: every evaluation
    records it, and a study runs hundreds."""
    src = Path(__file__).resolve().parent
    try:
        top = subprocess.run(["git", "-C", str(src), "rev-parse", "--show-toplevel"], capture_output=True,
                             text=True, timeout=5)
        if top.returncode != 0 or not (Path(top.stdout.strip()) / "src" / "robosteer").is_dir():
            return None
        head = subprocess.run(["git", "-C", str(src), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=5).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(src), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.TimeoutExpired):
        return None
    return {"commit": head, "dirty": bool(dirty)} if head else None


@functools.lru_cache(maxsize=1)
def library_versions() -> dict[str, str]:
    from importlib import metadata

    out = {}
    for name in LIBRARIES:
        for dist_name in (name, name.replace("_", "-")):
            try:
                out[name] = metadata.version(dist_name)
                break
            except metadata.PackageNotFoundError:
                continue
    return out


def device_name(device: torch.device | None) -> str:
    """The GPU's name, or the CPU model."""
    if device is not None and device.type == "cuda":
        return torch.cuda.get_device_name(device)
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def environment(device: torch.device | None = None) -> dict[str, Any]:
    """What decides whether a figure can be reproduced: the command, the code version, the library versions,
    the device, the number of processes and the torch threads (results are deterministic per machine and
    thread count)."""
    from robosteer import __version__

    dev = device if device is not None else torch.device("cpu")
    git = git_state()
    return {"command": command_line(), "robosteer": __version__, "git": dict(git) if git else None,
            "python": platform.python_version(), "libraries": dict(library_versions()), "platform": platform.platform(),
            "device": str(dev), "device_name": device_name(dev), "world_size": dist.world().size,
            "threads": torch.get_num_threads()}


def read_record(run: Path) -> list[dict[str, Any]]:
    """The invocations recorded in ``run/run.json`` (oldest first; [] when there is none or it is damaged)."""
    try:
        rows = json.loads((Path(run) / RUN_RECORD).read_text())["invocations"]
        return rows if isinstance(rows, list) else []
    except (OSError, ValueError, KeyError, TypeError):
        return []


def _write_record(run: Path, rows: list[dict[str, Any]]) -> None:
    tmp = Path(run) / (RUN_RECORD + ".tmp")
    tmp.write_text(json.dumps({"invocations": rows}, indent=1) + "\n")
    os.replace(tmp, Path(run) / RUN_RECORD)


def record_start(run: Path, device: torch.device | None = None, say: Callable[[str], None] | None = None) -> None:
    """Append this invocation to ``run.json``. Continuing a run with another number of processes or other
    library versions is allowed (the tests say where the result stays exact); it is said in one line."""
    rows = read_record(run)
    now = environment(device)
    if rows:
        before = rows[-1]
        changed = []
        if before.get("world_size") != now["world_size"]:
            n = now["world_size"]
            changed.append(f"{n} process{'es' if n != 1 else ''} (it ran with {before.get('world_size')})")
        if before.get("robosteer") != now["robosteer"]:
            changed.append(f"robosteer {now['robosteer']} (it ran with {before.get('robosteer')})")
        libs = before.get("libraries") or {}
        changed += [f"{k} {v} (it ran with {libs[k]})" for k, v in now["libraries"].items()
                    if k in libs and libs[k] != v]
        if changed:
            (say or (lambda m: print(m, file=sys.stderr)))(f"note: {run} continues with " + ", ".join(changed))
    rows.append({**now, "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "started_unix": time.time(),
                 "start_step": _checkpoint_step(run)})
    _write_record(run, rows)


def record_end(run: Path) -> None:
    """Close this invocation's entry: the end time, the wall time and the step of the last checkpoint (a
    killed run's entry has no end)."""
    if not dist.world().main:
        return
    rows = read_record(run)
    if rows and "ended" not in rows[-1]:
        rows[-1].update(ended=time.strftime("%Y-%m-%dT%H:%M:%S%z"), end_step=_checkpoint_step(run),
                        wall_s=round(time.time() - float(rows[-1].get("started_unix", time.time())), 3))
        _write_record(run, rows)


def _checkpoint_step(run: Path) -> int:
    """The step of ``run/last`` from its folder name (checkpoints/NNNNNN), 0 when there is none."""
    name = (Path(run) / "last").resolve().name if (Path(run) / "last").exists() else ""
    return int(name) if name.isdigit() else 0


def read_config(run: Path) -> dict[str, Any]:
    return json.loads((run / "config.json").read_text())


def check_resume(run: Path, saved: Any, cfg: Any, placement: Iterable[str] = PLACEMENT_FIELDS) -> None:
    """Refuse to resume ``run`` with a config that computes something else than the saved one (``saved`` and
    ``cfg`` are dataclasses of one type; the ``placement`` fields may differ)."""
    a, b = asdict(saved), asdict(cfg)
    for k in placement:
        a.pop(k, None), b.pop(k, None)
    diff = [k for k in a if a[k] != b.get(k)]
    if diff:
        raise RobosteerError(f"cannot resume {run}: config differs from the saved run in {', '.join(diff)}")


def save_checkpoint(run: Path, planner: Any, opt: torch.optim.Optimizer, step: int,
                    extra: dict[str, Any] | None = None) -> Path:
    """``run/checkpoints/NNNNNN`` (a loadable planner + train_state.pt), written to a temp folder and renamed;
    then ``run/last`` is repointed atomically. Rank 0 alone writes (the ranks' models are identical)."""
    ckpt = run / "checkpoints" / f"{step:06d}"
    if not dist.world().main:
        return ckpt
    tmp = ckpt.with_name(ckpt.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    planner.save(tmp)
    torch.save({"optimizer": opt.state_dict(), "step": step, "torch_rng": torch.get_rng_state(), **(extra or {})},
               tmp / "train_state.pt")
    if ckpt.exists():
        shutil.rmtree(ckpt)
    os.replace(tmp, ckpt)
    link = run / "last"
    tmp_link = run / "last.tmp"
    if tmp_link.is_symlink() or tmp_link.exists():
        tmp_link.unlink()
    tmp_link.symlink_to(Path("checkpoints") / ckpt.name)
    os.replace(tmp_link, link)
    return ckpt


def load_train_state(run: Path) -> dict[str, Any]:
    """``train_state.pt`` of the run's last checkpoint (``weights_only``: nothing is unpickled)."""
    return torch.load((run / "last").resolve() / "train_state.pt", weights_only=True, map_location="cpu")


def last_step(run: Path) -> int:
    """The step of the run's last checkpoint (0 when it has none)."""
    state = (run / "last").resolve() / "train_state.pt"
    if not (run / "last").exists() or not state.exists():
        return 0
    return int(torch.load(state, weights_only=True, map_location="cpu")["step"])


def restore_train_state(run: Path, opt: torch.optim.Optimizer) -> tuple[int, dict[str, Any]]:
    """Resume from the run's last checkpoint: the optimizer's state and torch's RNG restored, the metrics
    logged after the checkpoint dropped. Returns ``(step, state)`` (``state`` holds what else a trainer saved)."""
    state = load_train_state(run)
    opt.load_state_dict(state["optimizer"])
    torch.set_rng_state(state["torch_rng"])
    start = int(state["step"])
    truncate_metrics(run, start)
    return start, state


def truncate_metrics(run: Path, step: int) -> None:
    """Drop metrics logged after the checkpoint being resumed (the killed tail is recomputed identically)."""
    mpath = run / "metrics.jsonl"
    if mpath.exists() and dist.world().main:
        keep = [ln for ln in mpath.read_text().splitlines() if ln and json.loads(ln)["step"] <= step]
        mpath.write_text("".join(ln + "\n" for ln in keep))


def step_range(start: int, total: int, stop_after: int | None = None) -> range:
    """The steps one call of a trainer runs: from the resumed ``start`` to ``total``, at most ``stop_after``
    of them (tests stop a run part-way to resume it)."""
    return range(start, total if stop_after is None else min(total, start + stop_after))


def due(done: int, every: int, total: int) -> bool:
    """Whether a periodic action (evaluation, checkpoint) falls after step ``done``: every ``every`` steps and
    at the last one; never when ``every`` is 0."""
    return bool(every) and (done % every == 0 or done == total)


def train_or_resume(fn: Callable[..., Any], cfg: Any, run: Path, steps: int, until: int | None = None) -> Any:
    """Train ``run`` to ``steps`` with ``fn(cfg, run, resume=...)``: fresh, resumed from its last checkpoint, or
    skipped when already done. A folder that was started but never checkpointed is started again.

    ``until``: stop at that step of the ``steps``-step schedule (``fn(..., stop_after=...)``; the learning-rate
    schedule is still the one of ``steps``), where only that checkpoint is needed; it must be a saved step."""
    end = steps if until is None else min(steps, until)
    if (run / "last").exists():
        done = last_step(run)
        if done >= end:
            return None
        return fn(cfg, run, resume=True, **({} if end == steps else {"stop_after": end - done}))
    if run.exists():
        shutil.rmtree(run)
    return fn(cfg, run, **({} if end == steps else {"stop_after": end}))


__all__ = ["MetricsLogger", "PLACEMENT_FIELDS", "check_resume", "due", "last_step", "load_train_state", "open_run", "restore_train_state",
           "read_config", "resolve_device", "save_checkpoint", "step_range", "train_or_resume", "truncate_metrics",
           "write_config"]
