"""Permanence suite: containers hide cubes after a reveal; the planner must remember what was where.

Closed containers look identical, so at the pick decision the current frame carries no information about the
hidden cube. Button variants reveal the cubes while the robot walks to the button (the reveal is in the recent
window at the first pick); Video variants show the reveal as a conditioning video before the episode. Swap
variants put the first container back and then swap containers (the swap is visible) before the second pick,
by which time the reveal has left the recent window: only a persistent memory can answer.
"""

from __future__ import annotations

from robosteer.envs.memtable.spec import (
    BUTTON,
    COLOR_NAMES,
    CONTAINER,
    CUBE,
    EpisodeSpec,
    Event,
    ObjectSpec,
    Stage,
)
from robosteer.envs.memtable.tasks.base import MemTableTask, spaced_points
from robosteer.envs.registry import register_task
from robosteer.envs.memtable.world import episode_rng

CONTAINER_HALF = 14.0
CUBE_HALF = 7.0
CLOSE_STEPS = 10
SWAP_STEPS = 16
LEVELS = {
    #            containers, swaps, video reveal steps
    "easy": dict(containers=2, swaps=1, reveal=20),
    "medium": dict(containers=3, swaps=1, reveal=15),
    "hard": dict(containers=4, swaps=2, reveal=10),
}


class _Permanence(MemTableTask):
    button = True  # reveal while pressing a button, else a conditioning video
    swap = False  # two picks with container swaps in between

    def make_spec(self, seed: int, difficulty: str) -> EpisodeSpec:
        lv = LEVELS[difficulty]
        rng = episode_rng(seed, "layout")
        n_c, n_cubes = lv["containers"], 2 if self.swap else 1
        slots = spaced_points(rng, n_c, (84, 196), (36, 220), 48.0)
        colors = [COLOR_NAMES[k] for k in rng.permutation(len(COLOR_NAMES))[:n_cubes]]
        hide = [int(k) for k in rng.permutation(n_c)[:n_cubes]]  # container slot of each cube
        objects: list[ObjectSpec] = []
        for c, (y, x) in enumerate(slots):
            cube = hide.index(c) if c in hide else -1
            objects.append(
                ObjectSpec(CONTAINER, y, x, CONTAINER_HALF, covers=n_c + cube if cube >= 0 else -1, raised=True)
            )
        for k, c in enumerate(hide):
            objects.append(ObjectSpec(CUBE, slots[c][0], slots[c][1], CUBE_HALF, color=colors[k]))
        stages: list[Stage] = []
        events: dict[int, tuple[Event, ...]] = {}
        close = Event("close", CLOSE_STEPS)
        if self.button:
            b = len(objects)
            objects.append(ObjectSpec(BUTTON, float(rng.integers(222, 239)), float(rng.integers(40, 217)), 10.0))
            stages.append(Stage("press", b, "press the button"))
            events[0] = (close,)
        else:
            events[-1] = (Event("wait", lv["reveal"]), close)
        a = hide[0]
        stages.append(Stage("pick", a, f"lift the container hiding the {colors[0]} cube"))
        if self.swap:
            stages.append(Stage("place", a, "put the container back"))
            pairs = []
            for _ in range(lv["swaps"]):
                p, q = (int(v) for v in rng.permutation(n_c)[:2])
                pairs.append(Event("swap", SWAP_STEPS, p, q))
            events[len(stages) - 1] = tuple(pairs)
            stages.append(Stage("pick", hide[1], f"lift the container hiding the {colors[1]} cube"))
        lead = "Press the button" if self.button else "Watch the video"
        if self.swap:
            text = (
                f"{lead}, lift the container that hides the {colors[0]} cube and put it back, "
                f"then lift the container that hides the {colors[1]} cube."
            )
        else:
            text = f"{lead}, then lift the container that hides the {colors[0]} cube."
        gy, gx = 24.0 + float(rng.integers(0, 12)), 128.0 + float(rng.integers(-40, 41))
        return EpisodeSpec(
            task=self.name,
            seed=seed,
            difficulty=difficulty,
            instruction=text,
            objects=tuple(objects),
            stages=tuple(stages),
            gripper=(gy, gx),
            max_steps=120 * len(stages) + 80,
            events=events,
            video=not self.button,
        )


@register_task("ButtonUnmask", "permanence")
class ButtonUnmask(_Permanence):
    """Task: press the button; the open containers then close over the cubes; lift the container that hides
    the named cube.

    Randomizations: container slots (2/3/4 for easy/medium/hard, at least 48 px apart), which container hides
    the cube, the cube's color, the button's position, the gripper's start.

    Success: the hiding container is lifted (lifting any other container fails the episode).
    """


@register_task("VideoUnmask", "permanence")
class VideoUnmask(_Permanence):
    """Task: a conditioning video shows the open containers close over the cubes; lift the container that
    hides the named cube.

    Randomizations: as ButtonUnmask, without a button; the reveal lasts 20/15/10 steps (easy/medium/hard).

    Success: the hiding container is lifted.
    """

    button = False


@register_task("ButtonUnmaskSwap", "permanence")
class ButtonUnmaskSwap(_Permanence):
    """Task: press the button; containers close over two cubes; lift the container hiding the first cube and
    put it back; containers swap places (1/1/2 swaps for easy/medium/hard); lift the container hiding the
    second cube.

    Randomizations: container slots, which containers hide the cubes, the cube colors, the swapped pairs, the
    button's position, the gripper's start.

    Success: both hiding containers lifted in order, the first put back on its slot.
    """

    swap = True


@register_task("VideoUnmaskSwap", "permanence")
class VideoUnmaskSwap(_Permanence):
    """Task: a conditioning video shows containers close over two cubes; lift the container hiding the first
    cube and put it back; containers swap; lift the container hiding the second cube.

    Randomizations: as ButtonUnmaskSwap, without a button; reveal length by difficulty.

    Success: both hiding containers lifted in order, the first put back on its slot.
    """

    button = False
    swap = True
