"""Configs of the frozen-VLA lever's trainers (no torch import: the CLI reads them to build its options)."""

from __future__ import annotations

from dataclasses import dataclass

from robosteer.errors import RobosteerError


@dataclass
class BCConfig:
    demos_per_task: int = 40  # expert episodes per task (training states; failures dropped)
    steps: int = 1500  # optimizer steps
    batch: int = 64
    lr: float = 1e-3
    weight_decay: float = 0.0
    seed: int = 0
    hidden: int = 64  # Llama width
    layers: int = 2  # Llama decoder layers
    heads: int = 4
    image_size: int = 64  # the model's input (frames are area-averaged to it)
    patch_size: int = 16
    eval_trials: int = 1  # trials per evaluation state in the closing evaluation (0: none)
    threads: int = 0

    def __post_init__(self) -> None:
        for k in ("demos_per_task", "steps", "batch", "hidden", "layers", "heads", "image_size", "patch_size"):
            if getattr(self, k) < 1:
                raise RobosteerError(f"bc {k} must be >= 1, got {getattr(self, k)}")
        if self.image_size % self.patch_size or self.hidden % self.heads:
            raise RobosteerError("bc image_size must be a multiple of patch_size and hidden of heads")
        if self.lr <= 0:
            raise RobosteerError(f"bc lr must be > 0, got {self.lr}")


__all__ = ["BCConfig"]
