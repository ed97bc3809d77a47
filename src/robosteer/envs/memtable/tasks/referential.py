"""Referential suite: a brief cue (a glow, or a demonstration in a conditioning video) names which of several
identical objects the instruction means. By the decision the cue is over and the objects look alike again:
the instruction says "the cube that lit up", and only a memory of the cue grounds it.
"""

from __future__ import annotations

from robosteer.envs.memtable.spec import BIN, BUTTON, CUBE, PAD, EpisodeSpec, Event, ObjectSpec, Stage
from robosteer.envs.memtable.tasks.base import MemTableTask, spaced_points
from robosteer.envs.registry import register_task
from robosteer.envs.memtable.tasks.counting import BIN_HALF, BLOCK_HALF, BUTTON_HALF, PAD_HALF, _gripper
from robosteer.envs.memtable.world import episode_rng

GLOW_STEPS = 8
VISIT_STEPS = 24
SWAP_STEPS = 16
CUBE_COLOR = "blue"  # referential cubes all look the same


@register_task("PickHighlight", "referential")
class PickHighlight(MemTableTask):
    """Task: at the start some of the identical cubes light up, one after the other; put each cube that lit
    up into the bin (any order).

    Randomizations: cubes on the table (3 / 4 / 5) and how many light up (1 / 2 / 2 for easy/medium/hard),
    which ones, positions of cubes and bin, the gripper's start.

    Success: every cube that lit up is in the bin. Picking a cube that did not light up fails.
    """

    oracle_stages = frozenset({"place"})

    LEVELS = {"easy": (3, 1), "medium": (4, 2), "hard": (5, 2)}

    def make_spec(self, seed: int, difficulty: str) -> EpisodeSpec:
        rng = episode_rng(seed, "layout")
        n, k = self.LEVELS[difficulty]
        pts = spaced_points(rng, n + 1, (84, 220), (36, 220), 44.0)
        objects = [ObjectSpec(BIN, pts[0][0], pts[0][1], BIN_HALF)]
        objects += [ObjectSpec(CUBE, y, x, BLOCK_HALF, color=CUBE_COLOR) for y, x in pts[1:]]
        lit = sorted(int(j) + 1 for j in rng.permutation(n)[:k])
        stages = []
        for j in range(k):
            stages += [Stage("pick", lit[j], "pick up a cube that lit up", any_of=tuple(lit)),
                       Stage("place", 0, "drop it into the bin")]
        events = {-1: tuple(Event("highlight", GLOW_STEPS, a) for a in lit) + (Event("wait", 4),)}
        word = "cube that lit up" if k == 1 else "cubes that lit up"
        return EpisodeSpec(self.name, seed, difficulty, f"Put the {word} into the bin.", tuple(objects),
                           tuple(stages), _gripper(rng), 110 * len(stages) + 80, events=events, strict=True)


@register_task("VideoRepick", "referential")
class VideoRepick(MemTableTask):
    """Task: a conditioning video shows one of the identical cubes picked up (it glows, lifted); the cubes then
    trade places (visible swaps); pick up that same cube.

    Randomizations: cubes (2 / 3 / 4), swaps (1 / 1 / 2 for easy/medium/hard), which cube, positions, the
    gripper's start.

    Success: the cube from the video is picked up; any other cube fails.
    """

    oracle_stages = frozenset()

    LEVELS = {"easy": (2, 1), "medium": (3, 1), "hard": (4, 2)}

    def make_spec(self, seed: int, difficulty: str) -> EpisodeSpec:
        rng = episode_rng(seed, "layout")
        n, swaps = self.LEVELS[difficulty]
        pts = spaced_points(rng, n, (84, 220), (36, 220), 48.0)
        objects = [ObjectSpec(CUBE, y, x, BLOCK_HALF, color=CUBE_COLOR) for y, x in pts]
        target = int(rng.integers(n))
        evs = [Event("highlight", 2 * GLOW_STEPS, target)]
        for _ in range(swaps):
            p, q = (int(v) for v in rng.permutation(n)[:2])
            evs.append(Event("swap", SWAP_STEPS, p, q))
        evs.append(Event("wait", 4))
        stages = [Stage("pick", target, "pick up the cube from the video")]
        return EpisodeSpec(self.name, seed, difficulty, "Pick up the cube that was picked up in the video.",
                           tuple(objects), tuple(stages), _gripper(rng), 110 * len(stages) + 80,
                           events={-1: tuple(evs)}, video=True, strict=True)


class _VideoPlace(MemTableTask):
    """A cube on a pad and identical buttons; the video shows the cube carried to buttons in some order."""

    oracle_stages = frozenset({"pick"})

    LEVELS: dict[str, tuple[int, int]] = {}

    def make_spec(self, seed: int, difficulty: str) -> EpisodeSpec:
        rng = episode_rng(seed, "layout")
        n_buttons, visits = self.LEVELS[difficulty]
        pts = spaced_points(rng, n_buttons + 1, (84, 226), (36, 220), 50.0)
        (py, px), bpts = pts[0], pts[1:]
        objects = [ObjectSpec(PAD, py, px, PAD_HALF), ObjectSpec(CUBE, py, px, BLOCK_HALF, color="red")]
        buttons = list(range(2, 2 + n_buttons))
        objects += [ObjectSpec(BUTTON, y, x, BUTTON_HALF) for y, x in bpts]
        order = [buttons[int(j)] for j in rng.permutation(n_buttons)[:visits]]
        evs = tuple(Event("visit", VISIT_STEPS, 1, b) for b in order) + (Event("wait", 4),)
        stages: list[Stage] = []
        for b in order:
            others = tuple(("place", o) for o in buttons if o != b)
            stages += [Stage("pick", 1, "pick up the red cube"),
                       Stage("place", b, "put it on the button from the video", others, key=True)]
        return EpisodeSpec(self.name, seed, difficulty, self.instruction(visits), tuple(objects), tuple(stages),
                           _gripper(rng), 110 * len(stages) + 80, events={-1: evs}, video=True, strict=True)

    def instruction(self, visits: int) -> str:
        raise NotImplementedError


@register_task("VideoPlaceButton", "referential")
class VideoPlaceButton(_VideoPlace):
    """Task: a conditioning video shows the red cube carried onto one of several identical buttons and back;
    put the cube on that button.

    Randomizations: buttons (2 / 3 / 4 for easy/medium/hard), which one, positions of pad and buttons, the
    gripper's start.

    Success: the cube is put down on the button from the video; another button fails ('wrong place').
    """

    LEVELS = {"easy": (2, 1), "medium": (3, 1), "hard": (4, 1)}

    def instruction(self, visits: int) -> str:
        return "Put the red cube on the button it was put on in the video."


@register_task("VideoPlaceOrder", "referential")
class VideoPlaceOrder(_VideoPlace):
    """Task: a conditioning video shows the red cube carried onto several identical buttons in turn; put it
    on the same buttons in the same order.

    Randomizations: buttons and visits (2 and 2 / 3 and 2 / 4 and 3 for easy/medium/hard), the order,
    positions, the gripper's start.

    Success: every visit reproduced in order; a wrong button fails.
    """

    LEVELS = {"easy": (2, 2), "medium": (3, 2), "hard": (4, 3)}

    def instruction(self, visits: int) -> str:
        return "Put the red cube on the buttons it was put on in the video, in the same order."
