"""Action tokens the OpenVLA way: continuous actions become ids among the last 256 of a language model's vocabulary.

OpenVLA's convention (its ``ActionTokenizer`` and LIBERO evaluation code):

* a normalised action dimension is clipped to [-1, 1], then ``np.digitize`` against ``linspace(-1, 1, 256)``
  gives a bin ``d`` in 1..256, and the token is ``vocab_size - d``: larger values map to smaller ids, -1 to
  ``vocab_size - 1`` and 1 to ``vocab_size - 256``;
* a token decodes to the centre of its bin: ``centres[clip(vocab_size - id - 1, 0, 254)]`` with the 255 centres
  between the 256 edges, so a round trip is within half a bin (1/255) of the clipped input;
* a policy's outputs are un-normalised per dimension with the training data's 1st and 99th percentiles,
  ``0.5 (a + 1)(q99 - q01) + q01``, on the dimensions the mask selects (the gripper is not one of them);
* the gripper command is mapped from [0, 1] to [-1, 1] and binarised to its sign for the simulator.

Shapes: actions ``[..., D]``, token ids ``[..., D]`` (integers).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from robosteer.errors import RobosteerError

N_BINS = 256
STATS_FILE = "action_stats.json"


class ActionTokenizer:
    """Normalised actions <-> the last ``n_bins`` ids of a vocabulary of ``vocab_size`` tokens."""

    def __init__(self, vocab_size: int, n_bins: int = N_BINS, low: float = -1.0, high: float = 1.0):
        if vocab_size < n_bins:
            raise RobosteerError(f"a vocabulary of {vocab_size} ids has no room for {n_bins} action tokens")
        self.vocab_size, self.n_bins, self.low, self.high = int(vocab_size), int(n_bins), float(low), float(high)
        self.edges = np.linspace(low, high, n_bins)  # [n_bins] bin edges, as OpenVLA's ``bins``
        self.centres = (self.edges[:-1] + self.edges[1:]) / 2.0  # [n_bins - 1]
        self.clipped = 0  # input values outside [low, high] seen by encode, counted (then clipped)

    @property
    def first_id(self) -> int:
        """The smallest action token id (the vocabulary's last ``n_bins`` ids are the action tokens)."""
        return self.vocab_size - self.n_bins

    @property
    def half_bin(self) -> float:
        return (self.high - self.low) / (self.n_bins - 1) / 2.0

    def encode(self, actions: np.ndarray) -> np.ndarray:
        """``[..., D]`` normalised actions -> ``[..., D]`` token ids; out-of-range values are clipped and counted
        in ``self.clipped``."""
        a = np.asarray(actions, dtype=np.float64)
        if not np.all(np.isfinite(a)):
            raise RobosteerError("actions to tokenize hold NaN or infinity")
        out_of_range = (a < self.low) | (a > self.high)
        self.clipped += int(out_of_range.sum())
        d = np.digitize(np.clip(a, self.low, self.high), self.edges)  # 1..n_bins
        return (self.vocab_size - d).astype(np.int64)

    def decode(self, token_ids: np.ndarray) -> np.ndarray:
        """``[..., D]`` token ids -> ``[..., D]`` normalised actions at their bins' centres (ids outside the action
        range land on the nearest end bin, as OpenVLA's clip does)."""
        d = self.vocab_size - np.asarray(token_ids, dtype=np.int64)
        return self.centres[np.clip(d - 1, 0, len(self.centres) - 1)]

    def is_action(self, token_ids: np.ndarray) -> np.ndarray:
        t = np.asarray(token_ids)
        return (t >= self.first_id) & (t < self.vocab_size)


@dataclass
class ActionStats:
    """Per-dimension statistics of the training actions: ``q01``, ``q99`` and which dimensions are normalised
    (``mask``: false for the gripper, whose command is already in [0, 1])."""

    q01: list[float]
    q99: list[float]
    mask: list[bool] = field(default_factory=list)

    def __post_init__(self) -> None:
        if not self.mask:
            self.mask = [True] * len(self.q01)
        if not (len(self.q01) == len(self.q99) == len(self.mask)) or not self.q01:
            raise RobosteerError("action statistics need q01, q99 and mask of one length >= 1")

    @property
    def dim(self) -> int:
        return len(self.q01)

    @classmethod
    def from_actions(cls, actions: np.ndarray, mask: list[bool] | None = None) -> "ActionStats":
        """The 1st and 99th percentiles of ``[N, D]`` actions, per dimension."""
        a = np.asarray(actions, dtype=np.float64).reshape(-1, np.shape(actions)[-1])
        return cls(np.quantile(a, 0.01, axis=0).tolist(), np.quantile(a, 0.99, axis=0).tolist(),
                   list(mask) if mask is not None else [])

    def normalize(self, actions: np.ndarray) -> np.ndarray:
        """Raw ``[..., D]`` actions -> [-1, 1] (clipped) on the masked dimensions; the others unchanged."""
        a = np.asarray(actions, dtype=np.float64)
        lo, hi, m = np.asarray(self.q01), np.asarray(self.q99), np.asarray(self.mask)
        span = np.where(hi > lo, hi - lo, 1.0)
        return np.where(m, np.clip(2.0 * (a - lo) / span - 1.0, -1.0, 1.0), a)

    def unnormalize(self, actions: np.ndarray) -> np.ndarray:
        """[-1, 1] ``[..., D]`` -> raw actions: ``0.5 (a + 1)(q99 - q01) + q01`` on the masked dimensions."""
        a = np.asarray(actions, dtype=np.float64)
        lo, hi, m = np.asarray(self.q01), np.asarray(self.q99), np.asarray(self.mask)
        return np.where(m, 0.5 * (a + 1.0) * (hi - lo) + lo, a)

    def save(self, directory: str | Path) -> Path:
        p = Path(directory) / STATS_FILE
        p.write_text(json.dumps({"q01": self.q01, "q99": self.q99, "mask": self.mask}, indent=2) + "\n")
        return p

    @classmethod
    def load(cls, directory: str | Path, unnorm_key: str | None = None, prefer: tuple[str, ...] = ()) -> "ActionStats":
        """A policy folder's statistics: robosteer's ``action_stats.json``, else OpenVLA's per-dataset ones
        (``config.json``'s ``norm_stats`` or ``dataset_statistics.json``: ``{key: {"action": {q01, q99,
        mask}}}``), chosen by ``unnorm_key``, which may be left out where there is one dataset or where one of
        ``prefer`` is present (the first found: a suite's own datasets, as OpenVLA's LIBERO evaluation takes
        ``libero_goal``, else ``libero_goal_no_noops``)."""
        d = Path(directory)
        p = d / STATS_FILE
        if p.is_file():
            try:
                raw: dict[str, Any] = json.loads(p.read_text())
                return cls([float(x) for x in raw["q01"]], [float(x) for x in raw["q99"]],
                           [bool(x) for x in raw["mask"]])
            except (ValueError, KeyError, TypeError):
                raise RobosteerError(f"{p} is not an action-statistics file (q01, q99, mask)") from None
        stats, where = _dataset_stats(d)
        if stats is None:
            raise RobosteerError(f"{directory} has no {STATS_FILE} (nor OpenVLA's norm_stats): a policy folder "
                                 f"needs the action statistics its outputs are un-normalised with")
        keys = sorted(stats)
        if unnorm_key is None:
            unnorm_key = next((k for k in prefer if k in stats), None)
        if unnorm_key is None:
            if len(keys) != 1:
                raise RobosteerError(f"{where} holds statistics of {len(keys)} datasets ({', '.join(keys)}); "
                                     "choose one with --unnorm-key")
            unnorm_key = keys[0]
        if unnorm_key not in stats:
            raise RobosteerError(f"--unnorm-key {unnorm_key!r}: {where} has statistics for {', '.join(keys)}")
        try:
            a = stats[unnorm_key]["action"]
            q01 = [float(x) for x in a["q01"]]
            mask = [bool(x) for x in a.get("mask", [True] * len(q01))]
            return cls(q01, [float(x) for x in a["q99"]], mask)
        except (KeyError, TypeError, ValueError):
            raise RobosteerError(f"{where}: {unnorm_key!r} has no action q01 / q99") from None


def _dataset_stats(d: Path) -> tuple[dict[str, Any] | None, str]:
    """OpenVLA's per-dataset statistics of folder ``d`` and where they were read."""
    cfg = d / "config.json"
    if cfg.is_file():
        try:
            norm = json.loads(cfg.read_text()).get("norm_stats")
        except ValueError:
            norm = None
        if isinstance(norm, dict) and norm:
            return norm, f"{cfg} (norm_stats)"
    ds = d / "dataset_statistics.json"
    if ds.is_file():
        try:
            raw = json.loads(ds.read_text())
        except ValueError:
            raise RobosteerError(f"{ds} is not JSON") from None
        if isinstance(raw, dict) and raw:
            return raw, str(ds)
    return None, ""


def binarize_gripper(actions: np.ndarray, dim: int = -1) -> np.ndarray:
    """The gripper dimension mapped from [0, 1] to [-1, 1] and binarised to its sign (OpenVLA's
    ``normalize_gripper_action(binarize=True)``); a copy, the other dimensions unchanged."""
    a = np.array(actions, dtype=np.float64, copy=True)
    a[..., dim] = np.sign(2.0 * a[..., dim] - 1.0)
    return a


__all__ = ["ActionStats", "ActionTokenizer", "N_BINS", "STATS_FILE", "binarize_gripper"]
