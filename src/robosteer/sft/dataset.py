"""Oracle SFT data: the oracle planner on train seeds, one row per planner-driven decision.

A row holds the instruction, the keyframe-buffer and recent-window frames exactly as the planner would see
them, the target output with Qwen-space coordinates (``to_qwen_xy`` applied at build time, section 3.4 of
"Memory-Augmented VLM Planners for Long-Horizon VLA Control via RL") and the oracle's keyframe positions (the window frames that carry facts a later decision needs: the
reveal, the swap). Multi-pick episodes give several rows; later rows see the buffer the oracle built.

On disk (a versioned folder)::

    manifest.json          version, tasks, seeds, difficulty, image size, row counts, sha256 of the parts
    train/rows.jsonl       one JSON row per line; frame ids index frames.npz
    train/frames.npz       uint8 [N, S, S, 3], frames average-pooled to the planner's input size
    val/...                the same, from validation seeds
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np

from robosteer import __version__
from robosteer.envs.memtable.spec import without_swaps
from robosteer.envs.registry import SPLITS, get_task
from robosteer.envs.task import lockstep_batch
from robosteer.envs.memtable.world import episode_rng
from robosteer.errors import RobosteerError
from robosteer.planners.base import PlannerRequest
from robosteer.planners.contract import parse_output
from robosteer.planners.prompt import downsample
from robosteer.planners.scripted import OraclePlanner
from robosteer.rollout import RolloutConfig, rollout

DATASET_VERSION = 1
PERMANENCE = ("ButtonUnmask", "VideoUnmask", "ButtonUnmaskSwap", "VideoUnmaskSwap")


@dataclass
class SFTRow:
    task: str
    seed: int
    decision: int  # index of the planner call in its episode
    instruction: str
    keyframes: list[int]  # frame ids (into frames.npz), buffer order
    window: list[int]  # frame ids, oldest first
    target: str  # the output JSON the planner should emit
    positions: list[int]  # oracle keyframe positions (1-indexed into window)
    qwen_xy: list[int]  # the target coordinate, Qwen <x, y>
    verb: str
    variant: str = ""  # "" for the task as evaluated; "swap-free" for curriculum episodes (see build_dataset)


@dataclass
class _Frame:
    """What a planner request needs of a frame (the dataset stores images only)."""

    image: np.ndarray
    index: int = 0
    key: bool = False
    _small: Any = None


@dataclass
class SFTSplit:
    rows: list[SFTRow]
    frames: np.ndarray  # uint8 [N, S, S, 3]

    def request(self, row: SFTRow) -> PlannerRequest:
        f = self.frames
        return PlannerRequest(row.task, row.instruction, [_Frame(f[i]) for i in row.window],
                              [_Frame(f[i]) for i in row.keyframes], row.seed, row.decision)

    def __len__(self) -> int:
        return len(self.rows)


@dataclass
class SFTDataset:
    path: Path
    manifest: dict[str, Any]
    train: SFTSplit
    val: SFTSplit


def swap_free_seed(seed: int, fraction: float) -> bool:
    """Whether curriculum episode ``seed`` runs with its swaps replaced by waits (a fixed function of the
    seed, so a dataset is reproducible)."""
    return fraction > 0 and float(episode_rng(seed, "curriculum").random()) < fraction


class _SwapFree:
    """The curriculum's spec transform: the seeds in ``seeds`` run with every swap replaced by a wait (a class,
    not a closure, so it travels to env worker processes)."""

    def __init__(self, seeds: frozenset[int]):
        self.seeds = seeds

    def __call__(self, spec: Any) -> Any:
        return without_swaps(spec) if spec.seed in self.seeds else spec


def _collect(task: str, seeds: list[int], difficulty: str | None, size: int, cfg: RolloutConfig,
             frames: list[np.ndarray], progress: Callable[[int], None] | None,
             swap_free: float = 0.0) -> list[SFTRow]:
    rows: list[SFTRow] = []
    still = {s for s in seeds if swap_free_seed(s, swap_free) and _has_swaps(get_task(task).spec(s, difficulty))}

    batch = lockstep_batch(get_task(task), 64 * max(1, cfg.procs), cfg.procs)  # worker processes: 64 episodes each
    for lo in range(0, len(seeds), batch):
        results = rollout(task, seeds[lo : lo + batch], OraclePlanner(), replace(cfg, frame_size=size), difficulty,
                          keep_frames=True, spec_transform=_SwapFree(frozenset(still)) if still else None)
        rows += _rows(task, difficulty, size, results, frames, still)  # the batch's frames pooled, then dropped
        if progress:
            progress(len(seeds[lo : lo + batch]))
    return rows


def _rows(task: str, difficulty: str | None, size: int, results: list, frames: list[np.ndarray],
          still: set[int]) -> list[SFTRow]:
    """The SFT rows of oracle episodes, their frames pooled to ``size`` and appended to ``frames``."""
    rows: list[SFTRow] = []
    for res in results:
        ids: dict[int, int] = {}

        def fid(k: int) -> int:
            if k not in ids:
                ids[k] = len(frames)
                frames.append(downsample(res.frames[k].image, size))
            return ids[k]

        planner_calls = [c for c in res.calls if c.driver == "planner"]
        for d, call in enumerate(planner_calls):
            parsed = parse_output(call.output, len(call.window))
            if not parsed.valid:  # the oracle is always well-formed; guard anyway
                raise RuntimeError(f"oracle output invalid ({parsed.kind}) in {task} seed {res.seed}")
            rows.append(SFTRow(
                task=task, seed=res.seed, decision=d, instruction=_instruction(task, res.seed, difficulty),
                keyframes=[fid(k) for k in call.keyframes], window=[fid(k) for k in call.window],
                target=call.output, positions=list(parsed.positions),
                qwen_xy=[int(parsed.subgoal.a), int(parsed.subgoal.b)], verb=parsed.subgoal.verb,
                variant="swap-free" if res.seed in still else "",
            ))
    return rows


def _has_swaps(spec: Any) -> bool:
    return any(e.kind == "swap" for evs in spec.events.values() for e in evs)


def _instruction(task: str, seed: int, difficulty: str | None) -> str:
    return get_task(task).spec(seed, difficulty).instruction


def _write_split(d: Path, rows: list[SFTRow], frames: list[np.ndarray], size: int) -> dict[str, str]:
    d.mkdir(parents=True, exist_ok=True)
    text = "".join(json.dumps(asdict(r)) + "\n" for r in rows)
    (d / "rows.jsonl.tmp").write_text(text)
    os.replace(d / "rows.jsonl.tmp", d / "rows.jsonl")
    arr = np.stack(frames) if frames else np.zeros((0, size, size, 3), np.uint8)
    with open(d / "frames.tmp.npz", "wb") as fh:
        np.savez_compressed(fh, frames=arr)
    os.replace(d / "frames.tmp.npz", d / "frames.npz")
    return {"rows.jsonl": hashlib.sha256(text.encode()).hexdigest(),
            "frames.npz": hashlib.sha256((d / "frames.npz").read_bytes()).hexdigest()}


def build_dataset(out: str | Path, tasks: tuple[str, ...] = PERMANENCE, episodes_per_task: int = 2000,
                  val_episodes_per_task: int = 32, difficulty: str | None = None, image_size: int = 64,
                  oracle_stages: frozenset[str] | None = None, first_seed: int | None = None,
                  progress: Callable[[int], None] | None = None, swap_free: float = 0.5,
                  procs: int = 0) -> dict[str, Any]:
    """Run the oracle on train (and val) seeds of ``tasks`` and write the dataset folder.

    ``swap_free``: the fraction of *training* episodes of tasks with swaps that run with every swap replaced
    by a wait (a curriculum: there the target never moves, so reading the buffer pays off before swap
    tracking is learned). Validation rows always come from the task as evaluated. ``procs``: the oracle's
    episodes run in that many env worker processes (the same dataset, checksums included).
    """
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise RobosteerError(f"{out} exists and is not empty; choose a new --out (datasets are immutable)")
    for t in tasks:
        get_task(t)
    if episodes_per_task < 1 or val_episodes_per_task < 0:
        raise RobosteerError("--episodes must be >= 1 and --val-episodes >= 0")
    if not 0.0 <= swap_free <= 1.0:
        raise RobosteerError(f"--swap-free must be in [0, 1], got {swap_free}")
    t0 = time.perf_counter()
    if procs < 0:
        raise RobosteerError(f"--procs must be >= 0, got {procs}")
    cfg = RolloutConfig(oracle_stages=oracle_stages, procs=procs)
    lo_train = SPLITS["train"][0] if first_seed is None else first_seed
    parts, counts, seeds_info = {}, {}, {}
    for split, n, lo in (("train", episodes_per_task, lo_train), ("val", val_episodes_per_task, SPLITS["val"][0])):
        frames: list[np.ndarray] = []
        rows: list[SFTRow] = []
        for t in tasks:
            seeds = list(range(lo, lo + n))
            rows += _collect(t, seeds, difficulty, image_size, cfg, frames, progress,
                             swap_free if split == "train" else 0.0)
            seeds_info.setdefault(split, {})[t] = [seeds[0], seeds[-1]] if seeds else []
        parts[split] = _write_split(out / split, rows, frames, image_size)
        counts[split] = {"rows": len(rows), "frames": len(frames), "swap_free_rows": sum(bool(r.variant) for r in rows),
                         "per_task": {t: sum(r.task == t for r in rows) for t in tasks}}
    manifest = {
        "format": "robosteer-sft", "version": DATASET_VERSION, "robosteer": __version__,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "tasks": list(tasks),
        "difficulty": difficulty, "image_size": image_size, "swap_free": swap_free, "oracle_stages": None if oracle_stages is None else sorted(oracle_stages),
        "coordinates": "qwen <x, y> 0..1000 (to_qwen_xy at build time)", "seeds": seeds_info,
        "counts": counts, "sha256": parts, "build_s": round(time.perf_counter() - t0, 2),
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest


def load_dataset(path: str | Path, verify: bool = True) -> SFTDataset:
    p = Path(path)
    man_path = p / "manifest.json"
    if not man_path.is_file():
        raise RobosteerError(f"no SFT dataset at {p} (missing manifest.json; build one with `robosteer sft build`)")
    man = json.loads(man_path.read_text())
    if man.get("format") != "robosteer-sft" or man.get("version") != DATASET_VERSION:
        raise RobosteerError(f"{p}: dataset format {man.get('format')} v{man.get('version')} is not "
                             f"robosteer-sft v{DATASET_VERSION}; rebuild it")
    splits = {}
    for split in ("train", "val"):
        text = (p / split / "rows.jsonl").read_text()
        if verify and hashlib.sha256(text.encode()).hexdigest() != man["sha256"][split]["rows.jsonl"]:
            raise RobosteerError(f"{p / split / 'rows.jsonl'} does not match its manifest checksum")
        rows = [SFTRow(**json.loads(line)) for line in text.splitlines() if line]
        with np.load(p / split / "frames.npz") as z:
            frames = z["frames"]
        splits[split] = SFTSplit(rows, frames)
    return SFTDataset(p, man, splits["train"], splits["val"])


__all__ = ["PERMANENCE", "SFTDataset", "SFTRow", "SFTSplit", "build_dataset", "load_dataset"]
