"""The planner's output contract (MemER), shared by every backend.

A planner answers each call with JSON::

    {"current_subtask": "pick container at <551, 539>", "keyframe_positions": [3, 7]}

``current_subtask`` carries Qwen-space ``<x, y>`` (0..1000) coordinates; ``keyframe_positions`` are 1-indexed
into the recent window shown in that call. Every output is classified as valid or as one named kind of
invalid; bad output is data (counted, reported), never an exception.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

from robosteer.coords import CoordError, Subgoal, parse_subgoal

INVALID_KINDS = ("not_json", "missing_field", "bad_type", "bad_coordinate", "bad_position")


@dataclass(frozen=True)
class ParsedOutput:
    valid: bool
    kind: str = "valid"  # "valid" or one of INVALID_KINDS
    subgoal: Subgoal | None = None  # qwen space
    positions: tuple[int, ...] = field(default_factory=tuple)
    detail: str = ""


def format_output(subtask: str, positions: list[int] | tuple[int, ...] = ()) -> str:
    return json.dumps({"current_subtask": subtask, "keyframe_positions": [int(p) for p in positions]})


def parse_output(text: str, window_len: int) -> ParsedOutput:
    """Classify a planner output. ``window_len``: frames in the window shown (positions must be in 1..len)."""
    try:
        obj = json.loads(text)
    except (TypeError, ValueError, RecursionError) as e:
        return ParsedOutput(False, "not_json", detail=str(e)[:120])
    if not isinstance(obj, dict) or "current_subtask" not in obj or "keyframe_positions" not in obj:
        return ParsedOutput(False, "missing_field", detail="need current_subtask and keyframe_positions")
    sub, pos = obj["current_subtask"], obj["keyframe_positions"]
    if not isinstance(sub, str) or not isinstance(pos, list) or not all(
        isinstance(p, int) and not isinstance(p, bool) for p in pos
    ):
        return ParsedOutput(False, "bad_type", detail="current_subtask: str, keyframe_positions: list[int]")
    try:
        sg = parse_subgoal(sub, space="qwen")
    except CoordError as e:
        return ParsedOutput(False, "bad_coordinate", detail=str(e)[:120])
    if any(not 1 <= p <= window_len for p in pos):
        return ParsedOutput(False, "bad_position", subgoal=sg, detail=f"positions {pos} outside 1..{window_len}")
    return ParsedOutput(True, subgoal=sg, positions=tuple(pos))
