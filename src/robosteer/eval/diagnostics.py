"""Diagnostics for the silent failures of "Memory-Augmented VLM Planners for Long-Horizon VLA Control via RL" (sections 3.4 and 6.3; tables 1 and 2)."""

from __future__ import annotations

import math
from typing import Iterable


def coordinate_spread(coords: Iterable[tuple[float, float]], collapse_std: float = 15.0) -> dict:
    """Spread of predicted Qwen coordinates across diverse inputs.

    A planner that collapsed to a near-constant output (the paper's ``<101, 101>``) has a tiny spread even
    though its JSON parses and its SFT loss looks healthy. ``collapsed`` flags a std below ``collapse_std``
    Qwen units on both axes.
    """
    pts = [(float(x), float(y)) for x, y in coords]
    n = len(pts)
    if n == 0:
        return {"n": 0, "std_x": 0.0, "std_y": 0.0, "unique": 0, "collapsed": False}
    mx = sum(p[0] for p in pts) / n
    my = sum(p[1] for p in pts) / n
    sx = math.sqrt(sum((p[0] - mx) ** 2 for p in pts) / n)
    sy = math.sqrt(sum((p[1] - my) ** 2 for p in pts) / n)
    return {"n": n, "mean_x": mx, "mean_y": my, "std_x": sx, "std_y": sy, "unique": len(set(pts)),
            "collapsed": n > 1 and sx < collapse_std and sy < collapse_std}


def jaccard(pred: Iterable[int], oracle: Iterable[int]) -> float:
    """|A & B| / |A | B|; two empty selections agree (1.0)."""
    a, b = set(pred), set(oracle)
    if not a and not b:
        return 1.0
    return len(a & b) / len(a | b)


def coord_error(pred: tuple[float, float], target: tuple[float, float]) -> float:
    """Euclidean distance in Qwen units (0..1000; 1 unit = 0.256 px on the 256x256 image)."""
    return math.hypot(pred[0] - target[0], pred[1] - target[1])
