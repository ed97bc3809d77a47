"""What the planner sees at a decision point: the FIFO window, the keyframe buffer, and the ablations."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

from robosteer.memory.keyframes import KeyframeBuffer


class MemoryMode(str, Enum):
    """Buffer ablations of "Memory-Augmented VLM Planners for Long-Horizon VLA Control via RL", table 8."""

    standard = "standard"  # window + persistent buffer
    reset = "reset"  # buffer cleared at every decision point (no cross-pick persistence)
    no_fifo = "no_fifo"  # window not shown: buffer + the current frame; nominations index the current frame
    none = "none"  # no memory at all: the current frame only

    @classmethod
    def parse(cls, value: "str | MemoryMode") -> "MemoryMode":
        from robosteer.errors import RobosteerError
        from robosteer.registry import did_you_mean

        if isinstance(value, MemoryMode):
            return value
        v = str(value).replace("-", "_")
        try:
            return cls(v)
        except ValueError:
            raise RobosteerError(
                f"unknown memory mode {value!r}{did_you_mean(v, [m.value for m in cls])}"
            ) from None


@dataclass
class MemoryState:
    """Per-episode memory: every subsampled frame index seen so far, and the keyframe buffer.

    ``view()`` returns ``(keyframe_indices, window_indices)`` for the next planner call;
    ``nominate(positions, window)`` turns 1-indexed window positions into buffer entries.
    """

    mode: MemoryMode = MemoryMode.standard
    recent_frames: int = 8
    buffer: KeyframeBuffer = field(default_factory=KeyframeBuffer)
    seen: list[int] = field(default_factory=list)

    def observe(self, frame_index: int) -> None:
        self.seen.append(frame_index)

    def view(self) -> tuple[list[int], list[int]]:
        if not self.seen:
            return [], []
        if self.mode is MemoryMode.reset:
            self.buffer.reset()
        if self.mode in (MemoryMode.no_fifo, MemoryMode.none):
            window = self.seen[-1:]
        else:
            window = self.seen[-self.recent_frames :]
        if self.mode is MemoryMode.none:
            return [], window
        return self.buffer.keyframes(exclude=window), window

    def nominate(self, positions: list[int], window: list[int]) -> list[int]:
        """Add the frames at 1-indexed ``positions`` of ``window``; returns the frame indices added.

        Positions outside the window are the caller's to count as invalid; they are ignored here.
        """
        if self.mode is MemoryMode.none:
            return []
        idx = [window[p - 1] for p in positions if 1 <= p <= len(window)]
        self.buffer.nominate(idx)
        return idx
