"""Imitation suite: a conditioning video demonstrates a procedure (here: a pattern traced over a grid of
identical buttons); the robot must reproduce it. Pressed buttons darken, so the current frame shows which
buttons are done but never which comes next: only the demonstration, remembered, does.
"""

from __future__ import annotations

from robosteer.envs.memtable.spec import BIN, BUTTON, COLOR_NAMES, CUBE, PAD, WALL, EpisodeSpec, Event, ObjectSpec, Stage
from robosteer.envs.memtable.tasks.base import MemTableTask, spaced_points
from robosteer.envs.registry import register_task
from robosteer.envs.memtable.tasks.counting import BLOCK_HALF, PAD_HALF, _gripper
from robosteer.envs.memtable.world import NEAR_PX, episode_rng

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


@register_task("MoveCube", "imitation")
class MoveCube(MemTableTask):
    """Task: a conditioning video shows the cube moved onto one of several pads, either carried (lifted off
    the table) or pushed (slid along it); move it the same way to the same pad: ``pick`` then ``place``, or
    ``move`` over it then ``push`` it there.

    Randomizations: the pads (2 / 3 / 3 for easy/medium/hard), which pad, the method, positions, the cube's
    color, the gripper's start.

    Success: the cube on the demonstrated pad, moved the demonstrated way. Lifting a cube that was pushed in
    the video, or pushing one that was carried, fails ('wrong method'); another pad fails ('wrong place').
    """

    oracle_stages = frozenset()
    PADS = {"easy": 2, "medium": 3, "hard": 3}

    def make_spec(self, seed: int, difficulty: str) -> EpisodeSpec:
        rng = episode_rng(seed, "layout")
        n = self.PADS[difficulty]
        pts = spaced_points(rng, n + 1, (84, 220), (36, 220), 56.0)
        color = COLOR_NAMES[int(rng.integers(len(COLOR_NAMES)))]
        objects = [ObjectSpec(CUBE, pts[0][0], pts[0][1], BLOCK_HALF, color=color)]
        pads = []
        for y, x in pts[1:]:
            pads.append(len(objects))
            objects.append(ObjectSpec(PAD, y, x, PAD_HALF))
        dest = pads[int(rng.integers(n))]
        push = bool(rng.random() < 0.5)
        others = [p for p in pads if p != dest]
        if push:
            stages = [Stage("push", dest, "push the cube onto the pad from the video",
                            (("pick", 0),) + tuple(("push", p) for p in others), any_of=(0,))]
        else:
            stages = [Stage("pick", 0, "pick up the cube", tuple(("push", p) for p in pads)),
                      Stage("place", dest, "put it on the pad from the video", tuple(("place", p) for p in others))]
        dy, dx = objects[dest].y, objects[dest].x
        evs = (Event("route", 40, 0, path=((dy, dx),), lifted=not push), Event("wait", 4))
        return EpisodeSpec(self.name, seed, difficulty, f"Move the {color} cube the way the video did.",
                           tuple(objects), tuple(stages), _gripper(rng), 110 * len(stages) + 120,
                           events={-1: evs}, video=True, strict=True, max_decisions=8)


@register_task("RouteStick", "imitation")
class RouteStick(MemTableTask):
    """Task: a conditioning video shows the stick (a long cube) carried from its pad around a wall, through
    one of the gates beside the wall, to the goal pad; carry it the same way: through the same gate (``move
    cube at <gate>``) and onto the goal.

    Randomizations: which gate (2 / 2 / 3 for easy/medium/hard: above or below the wall, or a far one), the
    layout's offsets, the gripper's start.

    Success: the stick reaches the goal through the demonstrated gate. Another gate fails ('wrong route'), so
    does touching the wall ('hit wall').
    """

    oracle_stages = frozenset({"pick"})
    GATES = {"easy": 2, "medium": 2, "hard": 3}

    def make_spec(self, seed: int, difficulty: str) -> EpisodeSpec:
        rng = episode_rng(seed, "layout")
        cy = 140.0 + float(rng.integers(-8, 9))
        sx, gx = 32.0 + float(rng.integers(0, 5)), 224.0 - float(rng.integers(0, 5))
        wx = 128.0 + float(rng.integers(-4, 5))  # the start and goal sit >= 88 px from the wall on each side
        objects = [ObjectSpec(PAD, cy, sx, PAD_HALF), ObjectSpec(PAD, cy, gx, PAD_HALF),
                   ObjectSpec(CUBE, cy, sx, BLOCK_HALF, color="orange")]
        for dy in (-24.0, 0.0, 24.0):
            objects.append(ObjectSpec(WALL, cy + dy, wx, 12.0))
        gate_pts = [(cy - 84.0, wx), (cy + 84.0, wx), (cy - 84.0, wx + 56.0)][: self.GATES[difficulty]]
        gates = []
        for gy, gxx in gate_pts:
            gates.append(len(objects))
            objects.append(ObjectSpec(PAD, gy, gxx, PAD_HALF))
        way = gates[int(rng.integers(len(gates)))]
        others = tuple(g for g in gates if g != way)
        stages = [Stage("pick", 2, "pick up the stick"),
                  Stage("move", way, "carry it through the gate from the video", tuple(("move", g) for g in others),
                        key=False, avoid=others),
                  Stage("place", 1, "put it on the goal pad")]
        evs = (Event("route", 48, 2, path=((objects[way].y, objects[way].x), (cy, gx)), lifted=True),
               Event("wait", 4))
        return EpisodeSpec(self.name, seed, difficulty,
                           "Carry the stick to the goal pad the way the video did.", tuple(objects), tuple(stages),
                           _gripper(rng), 110 * len(stages) + 80, events={-1: evs}, video=True, strict=True)


@register_task("InsertPeg", "imitation")
class InsertPeg(MemTableTask):
    """Task: a conditioning video shows one of the identical pegs carried into one of the holes, entering it
    from the left or from the right; do the same: that peg, that hole, from that side (``move cube at <beside
    the hole>`` then ``place cube at <hole>``).

    Randomizations: pegs and holes (2 and 2 / 2 and 2 / 3 and 3 for easy/medium/hard), which peg, which hole,
    which side, positions, the gripper's start.

    Success: the demonstrated peg in the demonstrated hole, arriving from the demonstrated side. Another peg
    fails ('wrong cube'), another hole ('wrong place'), the other side ('wrong side').
    """

    oracle_stages = frozenset()
    LEVELS = {"easy": 2, "medium": 2, "hard": 3}

    def make_spec(self, seed: int, difficulty: str) -> EpisodeSpec:
        rng = episode_rng(seed, "layout")
        k = self.LEVELS[difficulty]
        holes = [(110.0 + 0.0 * j, 64.0 + 64.0 * j + float(rng.integers(-6, 7))) for j in range(k)]
        pegs = [(200.0, 60.0 + 68.0 * j + float(rng.integers(-6, 7))) for j in range(k)]
        objects = [ObjectSpec(BIN, y, x, 16.0) for y, x in holes]
        objects += [ObjectSpec(CUBE, y, x, BLOCK_HALF, color="purple") for y, x in pegs]
        hole = int(rng.integers(k))
        peg = k + int(rng.integers(k))
        side = -1 if rng.random() < 0.5 else 1
        hy, hx = holes[hole]
        beside = (hy, hx + side * (NEAR_PX + 10.0))
        evs = (Event("route", 40, peg, path=(beside, (hy, hx)), lifted=True), Event("wait", 4))
        stages = [Stage("pick", peg, "pick up the peg from the video"),
                  Stage("place", hole, "insert it into the hole from the video, from the same side",
                        tuple(("place", h) for h in range(k) if h != hole), key=False, side=side)]
        return EpisodeSpec(self.name, seed, difficulty,
                           "Insert the peg into the hole the way the video did.", tuple(objects), tuple(stages),
                           _gripper(rng), 110 * len(stages) + 160, events={-1: evs}, video=True, strict=True,
                           max_decisions=10)
