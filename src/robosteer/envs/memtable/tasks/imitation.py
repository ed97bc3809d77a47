"""Imitation suite: a conditioning video demonstrates a procedure (here: a pattern traced over a grid of
identical buttons); the robot must reproduce it. Pressed buttons darken, so the current frame shows which
buttons are done but never which comes next: only the demonstration, remembered, does.
"""

from __future__ import annotations

from robosteer.envs.memtable.spec import BUTTON, EpisodeSpec, Event, ObjectSpec, Stage
from robosteer.envs.memtable.tasks.base import MemTableTask, register_task
from robosteer.envs.memtable.tasks.counting import _gripper
from robosteer.envs.memtable.world import episode_rng

TRACE_STEPS = 10
GRID_BUTTON_HALF = 14.0  # presses can slip (spec.press_slip), with the grasp's noise model


@register_task("PatternLock", "imitation")
class PatternLock(MemTableTask):
    """Task: a conditioning video lights up buttons of a 3x3 grid one after the other (the pattern); press
    the same buttons in the same order.

    Randomizations: the pattern's length (2 / 3 / 4 for easy/medium/hard) and buttons, the grid's offset,
    the gripper's start.

    Success: the whole pattern pressed in order; any other button fails ('wrong button'), and an off-centre
    press can slip off ('slipped', the grasp slip model).
    """

    oracle_stages = frozenset()

    LENGTH = {"easy": 2, "medium": 3, "hard": 4}

    def make_spec(self, seed: int, difficulty: str) -> EpisodeSpec:
        rng = episode_rng(seed, "layout")
        oy, ox = 96.0 + float(rng.integers(0, 33)), 64.0 + float(rng.integers(0, 49))
        gap = 44.0
        objects = [ObjectSpec(BUTTON, oy + gap * r, ox + gap * c, GRID_BUTTON_HALF) for r in range(3) for c in range(3)]
        pattern = [int(j) for j in rng.permutation(9)[: self.LENGTH[difficulty]]]
        evs = tuple(Event("highlight", TRACE_STEPS, j) for j in pattern) + (Event("wait", 4),)
        stages = []
        for k, j in enumerate(pattern):
            rest = tuple(("press", q) for q in range(9) if q != j and q not in pattern[:k])
            stages.append(Stage("press", j, "press the next button of the pattern", rest))
        return EpisodeSpec(self.name, seed, difficulty, "Press the buttons in the order the video lit them up.",
                           tuple(objects), tuple(stages), _gripper(rng), 110 * len(stages) + 80,
                           events={-1: evs}, video=True, strict=True, press_slip=True)
