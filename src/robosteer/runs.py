"""Run folders, shared by every trainer (conventions of LeRobot and openpi)::

    runs/NAME/config.json                 the trainer's config (a resumed run must match it)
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

import json
import math
import os
import shutil
from dataclasses import asdict
from pathlib import Path
from typing import Any, Callable, Iterable

import torch

from robosteer import dist
from robosteer.errors import RobosteerError

# config fields that say where a run executes, not what it computes: they may change on resume
PLACEMENT_FIELDS = ("steps", "threads", "device", "workers")


class MetricsLogger:
    """Appends ``{"step": s, **metrics}`` to ``metrics.jsonl`` and the finite scalars to TensorBoard (when
    installed); on ranks other than 0, nothing."""

    def __init__(self, run: Path):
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
        if self.tb is not None:
            self.tb.close()


def resolve_device(name: str) -> torch.device:
    """``auto`` -> cuda when available, else cpu; anything else must name a usable torch device."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(name)
    except RuntimeError:
        raise RobosteerError(f"unknown device {name!r} (use auto, cpu, cuda or cuda:N)") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise RobosteerError(f"device {name!r} asked for but torch sees no CUDA device")
    return dev


def open_run(run: Path, resume: bool, threads: int = 0) -> None:
    """The checks every trainer makes before touching a run folder (one clear line on misuse)."""
    if threads:
        torch.set_num_threads(threads)
    if not resume and (run / "last").exists():
        raise RobosteerError(f"{run} already holds a run; pass --resume to continue it or choose a new --out")
    if resume and not (run / "last").exists():
        raise RobosteerError(f"nothing to resume in {run} (no {run / 'last'})")


def write_config(run: Path, cfg: Any) -> None:
    if dist.world().main:
        (run / "config.json").write_text(json.dumps(asdict(cfg), indent=2) + "\n")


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


def train_or_resume(fn: Callable[..., Any], cfg: Any, run: Path, steps: int) -> Any:
    """Train ``run`` to ``steps`` with ``fn(cfg, run, resume=...)``: fresh, resumed from its last checkpoint, or
    skipped when already done. A folder that was started but never checkpointed is started again."""
    if (run / "last").exists():
        if last_step(run) >= steps:
            return None
        return fn(cfg, run, resume=True)
    if run.exists():
        shutil.rmtree(run)
    return fn(cfg, run)


__all__ = ["MetricsLogger", "PLACEMENT_FIELDS", "check_resume", "due", "last_step", "load_train_state", "open_run", "restore_train_state",
           "read_config", "resolve_device", "save_checkpoint", "step_range", "train_or_resume", "truncate_metrics",
           "write_config"]
