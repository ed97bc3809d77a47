"""Counting suite: the robot repeats an action a given number of times and then stops by pressing a button.

After each repetition the table looks the same (the cube is back on its pad, or out of sight in the bin), so
at each decision the current frame cannot say how many repetitions are done: "once more" and "press the
button now" look equally right. Only a memory of the completed repetitions (the key frames in which each one
ended) answers. Tasks are strict: pressing the button too early or picking once too often fails.
"""

from __future__ import annotations

from robosteer.envs.memtable.spec import BIN, BUTTON, COLOR_NAMES, CUBE, PAD, EpisodeSpec, ObjectSpec, Stage
from robosteer.envs.memtable.tasks.base import MemTableTask, spaced_points
from robosteer.envs.registry import register_task
from robosteer.envs.memtable.world import episode_rng

BLOCK_HALF = 12.0  # counting cubes are blocks: a grasp that must succeed several times in a row
PAD_HALF = 18.0
BIN_HALF = 22.0
BUTTON_HALF = 10.0
TIMES = {"easy": (2, 3), "medium": (2, 3, 4), "hard": (3, 4, 5)}
NUMBER = {1: "once", 2: "twice", 3: "three times", 4: "four times", 5: "five times"}


def _button(rng) -> ObjectSpec:
    return ObjectSpec(BUTTON, float(rng.integers(222, 239)), float(rng.integers(40, 217)), BUTTON_HALF)


def _gripper(rng) -> tuple[float, float]:
    return 24.0 + float(rng.integers(0, 12)), 128.0 + float(rng.integers(-40, 41))


def _finish(stages: list[Stage], button: int, repeat: int) -> list[Stage]:
    """Mark each repetition's first subgoal with the alternative 'press the button now' (after the first
    repetition) and append the press stage, whose alternative is 'once more'."""
    out = []
    for k, st in enumerate(stages):
        first_of_rep = k % repeat == 0 and k > 0
        out.append(Stage(st.verb, st.target, st.text, ((("press", button),) if first_of_rep else ()), st.any_of,
                         st.key))
    out.append(Stage("press", button, "press the button", (("pick", stages[0].target),)))
    return out


@register_task("PickXtimes", "counting")
class PickXtimes(MemTableTask):
    """Task: pick the cube up and put it back on its pad X times (X is said once, in the instruction), then
    press the button.

    Randomizations: X (2-3 / 2-4 / 3-5 for easy/medium/hard), the pad's position, the cube's color, the
    button's position, the gripper's start.

    Success: exactly X pick-and-place repetitions, then the button. Pressing early ('pressed too early') or
    picking a further time ('wrong action') fails.
    """

    oracle_stages = frozenset()  # every decision may be the one to stop

    def make_spec(self, seed: int, difficulty: str) -> EpisodeSpec:
        rng = episode_rng(seed, "layout")
        times = int(rng.choice(TIMES[difficulty]))
        (y, x), = spaced_points(rng, 1, (90, 190), (50, 206), 0.0)
        color = COLOR_NAMES[int(rng.integers(len(COLOR_NAMES)))]
        objects = [ObjectSpec(PAD, y, x, PAD_HALF), ObjectSpec(CUBE, y, x, BLOCK_HALF, color=color), _button(rng)]
        reps = []
        for _ in range(times):
            reps += [Stage("pick", 1, f"pick up the {color} cube"), Stage("place", 0, "put it back on its pad",
                                                                            key=True)]
        stages = _finish(reps, 2, 2)
        return EpisodeSpec(self.name, seed, difficulty,
                           f"Pick up the {color} cube and put it back on its pad {NUMBER[times]}, then press the button.",
                           tuple(objects), tuple(stages), _gripper(rng), 110 * len(stages) + 80, strict=True)


@register_task("SwingXtimes", "counting")
class SwingXtimes(MemTableTask):
    """Task: move the cube from its pad to the other pad and back, X moves in all, then press the button.

    Randomizations: X (2-3 / 3-4 / 4-5 moves for easy/medium/hard), the two pads' positions, the cube's color,
    the button's position, the gripper's start. The frame shows which pad the cube is on (the parity of the
    moves so far), never how many moves are done.

    Success: exactly X moves, then the button; pressing early or moving once more fails.
    """

    oracle_stages = frozenset()

    MOVES = {"easy": (2, 3), "medium": (3, 4), "hard": (4, 5)}

    def make_spec(self, seed: int, difficulty: str) -> EpisodeSpec:
        rng = episode_rng(seed, "layout")
        times = int(rng.choice(self.MOVES[difficulty]))
        (ya, xa), (yb, xb) = spaced_points(rng, 2, (90, 190), (40, 216), 70.0)
        color = COLOR_NAMES[int(rng.integers(len(COLOR_NAMES)))]
        objects = [ObjectSpec(PAD, ya, xa, PAD_HALF), ObjectSpec(PAD, yb, xb, PAD_HALF),
                   ObjectSpec(CUBE, ya, xa, BLOCK_HALF, color=color), _button(rng)]
        reps = []
        for k in range(times):
            to = 1 if k % 2 == 0 else 0
            reps += [Stage("pick", 2, f"pick up the {color} cube"),
                     Stage("place", to, "put it on the other pad", key=True)]
        stages = _finish(reps, 3, 2)
        return EpisodeSpec(self.name, seed, difficulty,
                           f"Move the {color} cube to the other pad, back and forth, {times} moves in all, then press "
                           "the button.",
                           tuple(objects), tuple(stages), _gripper(rng), 110 * len(stages) + 80, strict=True)


@register_task("BinFill", "counting")
class BinFill(MemTableTask):
    """Task: put exactly N cubes (any of those on the table) into the bin, then press the button. The bin is
    closed: cubes dropped in are out of sight, and more cubes than N lie on the table.

    Randomizations: N (1-2 / 2-3 / 3-4 for easy/medium/hard), 1-2 extra cubes, positions of cubes, bin and
    button, cube colors, the gripper's start.

    Success: N cubes in the bin, then the button; pressing early or binning one more fails.
    """

    oracle_stages = frozenset()

    FILL = {"easy": (1, 2), "medium": (2, 3), "hard": (3, 4)}

    def make_spec(self, seed: int, difficulty: str) -> EpisodeSpec:
        rng = episode_rng(seed, "layout")
        n = int(rng.choice(self.FILL[difficulty]))
        total = n + int(rng.integers(1, 3))
        pts = spaced_points(rng, total + 1, (84, 200), (36, 220), 44.0)
        (by, bx), cubes = pts[0], pts[1:]
        objects = [ObjectSpec(BIN, by, bx, BIN_HALF)]
        colors = [COLOR_NAMES[int(k)] for k in rng.integers(len(COLOR_NAMES), size=total)]
        for (y, x), c in zip(cubes, colors):
            objects.append(ObjectSpec(CUBE, y, x, BLOCK_HALF, color=c))
        button = len(objects)
        objects.append(_button(rng))
        any_cube = tuple(range(1, total + 1))
        reps = []
        for k in range(n):
            reps += [Stage("pick", 1 + k, "pick up a cube", any_of=any_cube),
                     Stage("place", 0, "drop it into the bin", key=True)]
        stages = _finish(reps, button, 2)
        word = "cube" if n == 1 else "cubes"
        return EpisodeSpec(self.name, seed, difficulty,
                           f"Put exactly {n} {word} into the bin, then press the button.",
                           tuple(objects), tuple(stages), _gripper(rng), 110 * len(stages) + 80, strict=True)


@register_task("StopCube", "counting")
class StopCube(MemTableTask):
    """Task: a cube slides back and forth between its start and a mark; press the button while the cube is on
    the mark for the N-th time (N is said once, in the instruction). Until then the robot waits over the
    button (``move button at <y, x>``); each wait lasts a few steps, so the planner decides again and again.

    Randomizations: N (1-2 / 2-3 / 3-4 for easy/medium/hard), the track's start and mark, the sliding period
    (56-64 steps), the cube's color, the button's position, the gripper's start.

    Success: the button pressed during the N-th stay on the mark; any other moment fails ('pressed at the
    wrong time'), and an off-centre press can slip (the grasp slip model). The frame shows where the cube is,
    never how many times it has already reached the mark.
    """

    oracle_stages = frozenset()
    ARRIVALS = {"easy": (1, 2), "medium": (2, 3), "hard": (3, 4)}
    MARK_HALF = 24.0

    def make_spec(self, seed: int, difficulty: str) -> EpisodeSpec:
        rng = episode_rng(seed, "layout")
        n = int(rng.choice(self.ARRIVALS[difficulty]))
        y = 100.0 + float(rng.integers(0, 60))
        x0, x1 = (40.0, 200.0) if rng.random() < 0.5 else (200.0, 40.0)
        period = int(rng.integers(56, 65)) // 2 * 2
        color = COLOR_NAMES[int(rng.integers(len(COLOR_NAMES)))]
        objects = [ObjectSpec(PAD, y, x1, self.MARK_HALF), ObjectSpec(CUBE, y, x0, BLOCK_HALF, color=color),
                   ObjectSpec(BUTTON, float(rng.integers(214, 232)), float(rng.integers(60, 197)), 14.0)]
        stages = [Stage("press", 2, "press the button when the cube reaches the mark", visits=n)]
        steps = period * (n + 1) + 60
        return EpisodeSpec(self.name, seed, difficulty,
                           f"Press the button when the {color} cube reaches the mark for the "
                           f"{['first', 'second', 'third', 'fourth'][n - 1]} time.",
                           tuple(objects), tuple(stages), _gripper(rng), steps, strict=True, press_slip=True,
                           slider=(1, 0, period), max_decisions=steps // 3)
