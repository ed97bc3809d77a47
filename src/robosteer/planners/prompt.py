"""The MemER prompt layout, shared by every backend.

Order: system text, ``Task: <instruction>``, the keyframe buffer ("selected frames of particular
importance"), then the recent window, oldest first, numbered 1..N (the numbers ``keyframe_positions`` refer
to). The tiny backend consumes these parts as structured inputs; text backends render them with
:func:`prompt_text`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

SYSTEM = (
    "You are the high-level planner of a robot. From the task, the keyframes you selected earlier and the "
    "recent frames, give the current subtask as '<verb> <object> at <x, y>' with x, y in 0..1000, and the "
    "positions (1-indexed) of recent frames worth remembering. Answer with JSON: "
    '{"current_subtask": ..., "keyframe_positions": [...]}.'
)
KEYFRAME_HEADER = "Selected frames of particular importance:"
WINDOW_HEADER = "Recent frames, oldest first:"


@dataclass
class PromptParts:
    system: str
    task: str
    keyframes: list[np.ndarray]  # uint8 [H, W, 3], buffer order
    window: list[np.ndarray]  # uint8 [H, W, 3], oldest first


def prompt_parts(request: Any) -> PromptParts:
    return PromptParts(SYSTEM, f"Task: {request.instruction}",
                       [f.image for f in request.keyframes], [f.image for f in request.window])


def prompt_text(parts: PromptParts, image_token: str = "<image>") -> str:
    """A flat text rendering with one ``image_token`` per frame (the hf backend expands these)."""
    lines = [parts.system, parts.task, KEYFRAME_HEADER]
    lines += [f"Keyframe {k + 1}: {image_token}" for k in range(len(parts.keyframes))] or ["(none)"]
    lines.append(WINDOW_HEADER)
    lines += [f"Frame {k + 1}: {image_token}" for k in range(len(parts.window))]
    return "\n".join(lines)


def downsample(image: np.ndarray, size: int) -> np.ndarray:
    """Average-pool a square uint8 image to ``size`` x ``size`` (an integer factor); uint8 out."""
    h = image.shape[0]
    if h == size:
        return image
    if h % size:
        raise ValueError(f"cannot pool a {h}px frame to {size}px")
    f = h // size
    total = image.reshape(size, f, size, f, 3).sum(axis=(1, 3), dtype=np.uint32)
    return ((total + (f * f) // 2) // (f * f)).astype(np.uint8)  # rounded mean, integer arithmetic
