"""Coordinates and subgoal text.

Two spaces, two crossings ("Memory-Augmented VLM Planners for Long-Horizon VLA Control via RL", section 3.4):

* actor-facing (GroundSG): ``"<verb> <object> at <y, x>"`` -- pixel row, column on the 256x256 front image;
* planner-facing (Qwen-VL native grounding): ``<x, y>`` normalised to 0..1000.

``to_qwen_xy`` is applied when SFT targets are built, ``from_qwen_xy`` right before the actor. Training a
Qwen-VL planner on raw pixel targets made it collapse to a constant near-origin output in the seed; keeping the
two spaces explicit (and refusing out-of-range values instead of clamping them) is what prevents that.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal

IMAGE_SIZE = 256
QWEN_MAX = 1000

Space = Literal["pixel", "qwen"]


class CoordError(ValueError):
    """A coordinate or subgoal string that is malformed or outside its space. Never clamped silently."""


def _check(value: float, lo: float, hi: float, what: str) -> None:
    if not (lo <= value <= hi):  # also false for NaN
        raise CoordError(f"{what}={value!r} outside [{lo}, {hi}]")


def to_qwen_xy(y: float, x: float, size: int = IMAGE_SIZE) -> tuple[int, int]:
    """Pixel ``<y, x>`` on a ``size`` x ``size`` image -> Qwen ``<x, y>`` in 0..1000 (integers)."""
    _check(y, 0, size, "pixel y")
    _check(x, 0, size, "pixel x")
    return round(x * QWEN_MAX / size), round(y * QWEN_MAX / size)


def from_qwen_xy(qx: float, qy: float, size: int = IMAGE_SIZE) -> tuple[float, float]:
    """Qwen ``<x, y>`` in 0..1000 -> pixel ``<y, x>`` (floats; the actor rounds as it needs)."""
    _check(qx, 0, QWEN_MAX, "qwen x")
    _check(qy, 0, QWEN_MAX, "qwen y")
    return qy * size / QWEN_MAX, qx * size / QWEN_MAX


_SUBGOAL = re.compile(
    r"^\s*(?P<verb>[a-z_]+)\s+(?P<obj>[a-z_][a-z_ ]*?)\s+at\s+<\s*(?P<a>-?\d+(?:\.\d+)?)\s*,\s*(?P<b>-?\d+(?:\.\d+)?)\s*>\s*$"
)


@dataclass(frozen=True)
class Subgoal:
    """A grounded subgoal. ``a, b`` are ``y, x`` in pixel space and ``x, y`` in qwen space."""

    verb: str
    obj: str
    a: float
    b: float
    space: Space = "pixel"

    @property
    def pixel_yx(self) -> tuple[float, float]:
        if self.space == "pixel":
            return self.a, self.b
        return from_qwen_xy(self.a, self.b)

    def to_space(self, space: Space) -> "Subgoal":
        if space == self.space:
            return self
        if space == "qwen":
            qx, qy = to_qwen_xy(self.a, self.b)
            return Subgoal(self.verb, self.obj, qx, qy, "qwen")
        y, x = from_qwen_xy(self.a, self.b)
        return Subgoal(self.verb, self.obj, y, x, "pixel")

    def text(self) -> str:
        return format_subgoal(self.verb, self.obj, self.a, self.b)


def format_subgoal(verb: str, obj: str, a: float, b: float) -> str:
    """``"pick container at <a, b>"`` with integer coordinates, in whichever space ``a, b`` are."""
    return f"{verb} {obj} at <{int(round(a))}, {int(round(b))}>"


def parse_subgoal(text: str, space: Space = "pixel") -> Subgoal:
    """Parse ``"<verb> <object> at <a, b>"``; raise :class:`CoordError` if malformed or out of range."""
    if not isinstance(text, str):
        raise CoordError(f"subgoal must be text, got {type(text).__name__}")
    m = _SUBGOAL.match(text.lower())
    if m is None:
        raise CoordError(f"malformed subgoal {text!r}: expected '<verb> <object> at <a, b>'")
    a, b = float(m["a"]), float(m["b"])
    hi = IMAGE_SIZE if space == "pixel" else QWEN_MAX
    names = ("y", "x") if space == "pixel" else ("x", "y")
    _check(a, 0, hi, f"{space} {names[0]}")
    _check(b, 0, hi, f"{space} {names[1]}")
    return Subgoal(m["verb"], m["obj"].strip(), a, b, space)
