"""The tiny planner's settings (``--tiny KEY=VALUE``), apart from the model so configs load without torch."""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any


@dataclass
class TinyConfig:
    image_size: int = 64  # frames are average-pooled to this size before the encoder
    d_model: int = 128  # width of patch tokens and of the decoder
    n_layers: int = 3  # decoder layers
    n_heads: int = 4
    mlp_ratio: int = 4
    max_len: int = 96  # prompt + completion tokens
    max_new_tokens: int = 40
    freeze_encoder: bool = False  # train only the decoder (the frame encoder stays at its initialization)
    text_conditioning: bool = True  # patch tokens attend to the instruction before the decoder reads them
    temporal_attention: bool = True  # each grid cell attends to the same cell in every frame shown
    constrained: bool = False  # grammar-constrained decoding (off: format failures are RL's to handle)
    seed: int = 0  # parameter initialization

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "TinyConfig":
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown TinyConfig fields {sorted(unknown)}")
        return cls(**d)


__all__ = ["TinyConfig"]
