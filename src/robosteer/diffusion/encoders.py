"""Condition encoders of the video planner: one vector per instruction or goal image, in one embedding space.

* :class:`TextEncoder` -- the embedded instruction encoder: the mean of learned word embeddings, projected and
  L2-normalised (the instructions of a suite are short, fixed phrases; a word outside the vocabulary the model
  was trained with is an error, not a silent zero).
* :class:`EmbeddedImageEncoder` -- a small conv net trained beside the video model, so the default works with
  no downloaded weights.
* :class:`ClipImageEncoder` -- CLIP's projected image embedding (512-d for ViT-B/32, "Learning Transferable
  Visual Models From Natural Language Supervision") through transformers' ``CLIPVisionModelWithProjection``
  loaded from a local folder, frozen. (``open_clip`` needs torchvision, which does not load beside the CPU
  torch build this project installs.)

Both image encoders take uint8 frames ``[N, H, W, 3]`` and return float ``[N, D]`` of unit norm.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from robosteer.errors import RobosteerError

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)  # OpenAI CLIP's preprocessing (used when the folder names none)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


def words(text: str) -> list[str]:
    return re.findall(r"[a-z0-9]+", text.lower())


def vocabulary(texts: list[str]) -> list[str]:
    return sorted({w for t in texts for w in words(t)})


class TextEncoder(nn.Module):
    def __init__(self, vocab: list[str], dim: int):
        super().__init__()
        self.vocab = list(vocab)
        self.index = {w: i for i, w in enumerate(self.vocab)}
        self.embed = nn.EmbeddingBag(len(self.vocab), dim, mode="mean")
        self.proj = nn.Linear(dim, dim)

    def ids(self, text: str) -> list[int]:
        unknown = [w for w in words(text) if w not in self.index]
        if unknown or not words(text):
            raise RobosteerError(f"instruction {text!r} has words the video model was not trained with "
                                 f"({', '.join(unknown) or 'no words'}); train it on this task (robosteer video train --tasks ...)")
        return [self.index[w] for w in words(text)]

    def forward(self, texts: list[str]) -> torch.Tensor:
        ids = [self.ids(t) for t in texts]
        flat = torch.tensor([i for row in ids for i in row], dtype=torch.long)
        offsets = torch.tensor(np.cumsum([0] + [len(r) for r in ids[:-1]]), dtype=torch.long)
        dev = self.embed.weight.device
        return nn.functional.normalize(self.proj(self.embed(flat.to(dev), offsets.to(dev))), dim=-1)


def to_unit(frames: "np.ndarray | torch.Tensor") -> torch.Tensor:
    """uint8 ``[N, H, W, 3]`` -> float ``[N, 3, H, W]`` in [-1, 1]."""
    x = torch.as_tensor(np.asarray(frames))
    if x.ndim != 4 or x.shape[-1] != 3:
        raise RobosteerError(f"goal images must be uint8 [N, H, W, 3], got shape {tuple(x.shape)}")
    return x.permute(0, 3, 1, 2).float() / 127.5 - 1.0


class EmbeddedImageEncoder(nn.Module):
    kind = "embedded"

    def __init__(self, size: int, dim: int, width: int = 32):
        super().__init__()
        self.size = size
        self.net = nn.Sequential(
            nn.Conv2d(3, width, 3, 2, 1), nn.SiLU(),
            nn.Conv2d(width, width * 2, 3, 2, 1), nn.SiLU(),
            nn.Conv2d(width * 2, width * 2, 3, 2, 1), nn.SiLU(),
            nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Linear(width * 2, dim))

    def forward(self, frames: "np.ndarray | torch.Tensor") -> torch.Tensor:
        x = to_unit(frames).to(self.net[0].weight.device)
        if x.shape[-1] != self.size or x.shape[-2] != self.size:
            raise RobosteerError(f"goal image is {x.shape[-2]}x{x.shape[-1]}, the video model's frames are "
                                 f"{self.size}x{self.size}")
        return nn.functional.normalize(self.net(x), dim=-1)


class ClipImageEncoder(nn.Module):
    """CLIP's image tower from ``path`` (a folder holding ``config.json`` and weights), frozen."""

    kind = "clip"

    def __init__(self, path: str | Path):
        super().__init__()
        path = Path(path)
        if not (path / "config.json").exists():
            raise RobosteerError(f"no CLIP checkpoint in {path} (a folder saved by transformers' "
                                 "CLIPVisionModelWithProjection / CLIPModel.save_pretrained)")
        try:
            from transformers import CLIPVisionModelWithProjection
        except ImportError:
            raise RobosteerError("the CLIP goal encoder needs transformers: pip install -e '.[video]'") from None
        self.model = CLIPVisionModelWithProjection.from_pretrained(str(path)).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.res = int(self.model.config.image_size)
        mean, std = CLIP_MEAN, CLIP_STD
        pre = path / "preprocessor_config.json"
        if pre.exists():
            cfg = json.loads(pre.read_text())
            mean, std = cfg.get("image_mean", mean), cfg.get("image_std", std)
        self.register_buffer("mean", torch.tensor(mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std).view(1, 3, 1, 1), persistent=False)

    @property
    def dim(self) -> int:
        return int(self.model.config.projection_dim)

    @torch.no_grad()
    def forward(self, frames: "np.ndarray | torch.Tensor") -> torch.Tensor:
        x = (to_unit(frames).to(self.mean.device) + 1.0) / 2.0
        x = nn.functional.interpolate(x, size=(self.res, self.res), mode="bicubic", align_corners=False).clamp(0, 1)
        out = self.model(pixel_values=(x - self.mean) / self.std)
        return nn.functional.normalize(out.image_embeds.float(), dim=-1)


def image_encoder(spec: str, size: int, dim: int) -> Any:
    """``embedded`` or ``clip:PATH``."""
    if spec == "embedded":
        return EmbeddedImageEncoder(size, dim)
    if spec.startswith("clip:"):
        return ClipImageEncoder(spec[len("clip:"):])
    raise RobosteerError(f"unknown goal encoder {spec!r}: use embedded or clip:PATH (a local CLIP folder)")


__all__ = ["ClipImageEncoder", "EmbeddedImageEncoder", "TextEncoder", "image_encoder", "to_unit", "vocabulary",
           "words"]
