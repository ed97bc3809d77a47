"""MemER keyframe buffer: temporal single-linkage clustering of nominated frames.

At every planner call the planner nominates frames of the recent window (1-indexed positions, converted to
episode frame indices by the caller). All nominations of the episode, duplicates included, are kept. To read
the buffer (MemER, as "Memory-Augmented VLM Planners for Long-Horizon VLA Control via RL" section 3.1 uses it):

1. sort every nominated index;
2. start a new cluster wherever the gap to the previous index exceeds ``merge_distance``;
3. represent each cluster by its ``median_low`` index (an index that really was nominated);
4. keep the last ``capacity`` representatives, minus frames already in the window shown in this call.

Indices are in *subsampled* frames (one frame per ``frame_subsample`` env steps), as MemER clusters them.
"""

from __future__ import annotations

import statistics
from dataclasses import dataclass, field
from typing import Iterable


@dataclass
class KeyframeBuffer:
    merge_distance: int = 8
    capacity: int = 8
    nominations: list[int] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.merge_distance < 0:
            raise ValueError(f"merge_distance must be >= 0, got {self.merge_distance}")
        if self.capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {self.capacity}")

    def nominate(self, frame_indices: Iterable[int]) -> None:
        for i in frame_indices:
            if int(i) < 0:
                raise ValueError(f"frame index must be >= 0, got {i}")
            self.nominations.append(int(i))

    def clusters(self) -> list[list[int]]:
        out: list[list[int]] = []
        for i in sorted(self.nominations):
            if out and i - out[-1][-1] <= self.merge_distance:
                out[-1].append(i)
            else:
                out.append([i])
        return out

    def representatives(self) -> list[int]:
        return [statistics.median_low(c) for c in self.clusters()]

    def keyframes(self, exclude: Iterable[int] = ()) -> list[int]:
        """The buffer as shown to the planner: last ``capacity`` representatives not in ``exclude``."""
        skip = set(exclude)
        return [r for r in self.representatives()[-self.capacity :] if r not in skip]

    def reset(self) -> None:
        self.nominations.clear()
