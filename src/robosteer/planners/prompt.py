"""The MemER prompt layout, shared by every backend.

Order: system text, ``Task: <instruction>``, the keyframe buffer ("selected frames of particular
importance"), then the recent window, oldest first, numbered 1..N (the numbers ``keyframe_positions`` refer
to). The tiny backend consumes these parts as structured inputs; text backends render them with
:func:`prompt_text`.
"""

from __future__ import annotations

import hashlib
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
    """Average-pool a square uint8 image to ``size`` x ``size`` (an integer factor); uint8 out.

    Rounded integer mean. The block sums add whole rows, then whole pixel columns, as strided slices (about
    10x faster than one ``sum`` over the two block axes, which numpy walks element by element)."""
    h = image.shape[0]
    if h == size:
        return image
    if h % size:
        raise ValueError(f"cannot pool a {h}px frame to {size}px")
    f = h // size
    acc = np.uint16 if f <= 16 else np.uint32  # 16 * 16 * 255 < 2**16
    rows = image.reshape(size, f, h, image.shape[-1])
    total = rows[:, 0].astype(acc)
    for j in range(1, f):
        total += rows[:, j]
    cols = total.reshape(size, size, f, image.shape[-1])
    out = cols[:, :, 0].copy()
    for j in range(1, f):
        out += cols[:, :, j]
    return ((out + (f * f) // 2) // (f * f)).astype(np.uint8)  # rounded mean, integer arithmetic


def keep_on(f: Any, name: str, value: Any) -> None:
    """Store a derived value on a frame object (a bare array cannot hold one: nothing is kept)."""
    if hasattr(f, "image"):
        try:
            setattr(f, name, value)
        except AttributeError:
            pass


def pooled(f: Any, size: int, memo: dict | None = None) -> np.ndarray:
    """A frame (or bare image) pooled to ``size`` px, kept on the frame object (``f._small``) for its next use.
    ``memo`` (one call's, while its frames live): frames that share an image object share its pooled pixels."""
    small = getattr(f, "_small", None) if hasattr(f, "image") else None
    if small is None or small.shape[0] != size:
        src = np.asarray(f.image if hasattr(f, "image") else f)
        small = memo.get(id(src)) if memo is not None else None
        if small is None:
            small = downsample(src, size)
            if memo is not None:
                memo[id(src)] = small
        keep_on(f, "_small", small)
    return small


def frame_key(f: Any, size: int, memo: dict | None = None) -> bytes:
    """A 16-byte digest of a frame's pixels pooled to ``size`` px (equal frames in different objects get equal
    keys), kept on the frame beside the pooled pixels it was computed from. Env worker processes compute it
    where they pool a frame (it travels with the frame), so the planner's process only reads it. ``memo``: as
    :func:`pooled`'s (frames sharing pooled pixels share their digest)."""
    small = pooled(f, size, memo)
    c = getattr(f, "_key", None)
    if c is not None and c[0] is small:
        return c[1]
    key = memo.get(("key", id(small))) if memo is not None else None
    if key is None:
        key = digest(small)
        if memo is not None:
            memo[("key", id(small))] = key
    keep_on(f, "_key", (small, key))
    return key


def digest(pixels: np.ndarray) -> bytes:
    """The 16-byte digest :func:`frame_key` keeps: equal pixels, equal digests."""
    return hashlib.blake2b(pixels.tobytes(), digest_size=16).digest()
