"""From a generated video to actions.

MemTable-Goal (:func:`memtable_plan`). As AVDC reads the object's motion from the video and the object's
whereabouts from the simulator's segmentation, the plan takes *what happens* from the generated frames and
*where things are now* from the world:

* each cube is looked for in the video's last frame by its colour (for the red cube, the button's disc
  excluded: they share a red); a cube found more than ``MOVED_PX`` from where it is now has been moved there;
  a visible cube the last frame no longer shows has gone into the bin (the bin hides what it holds);
* the button has been pressed when the pixel at its centre shows the pressed colour in the last frame;
* the plan is ``press`` (if the video pressed a button not pressed yet), then ``pick`` the cube that changed
  most at its current place and ``place`` it where the video put it (the bin's place when it vanished). A
  video in which nothing changes gives no plan: counted as invalid, never a crash.

The subgoals go to the frozen grounded actor of the memory lever (:class:`robosteer.actors.grounded.GroundedActor`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from robosteer.coords import Subgoal
from robosteer.envs.memtable.goal import BLUE, GREEN, RED, SLOT_BIN, SLOT_BUTTON
from robosteer.envs.memtable.render import SIZE
from robosteer.envs.memtable.spec import COLORS

COLOR_TOL = 70.0  # RGB distance within which a pixel shows a cube's colour
MOVED_PX = 14.0  # a cube found this far (256 px frame) from where it is has been moved
BUTTON_UP = np.array((200, 40, 40), float)
BUTTON_DOWN = np.array((120, 70, 70), float)
BUTTON_R = 12.0
CUBE_NAMES = {RED: "red", GREEN: "green", BLUE: "blue"}


@dataclass
class Plan:
    subgoals: list[Subgoal]
    reason: str  # what the video showed, or why there is no plan

    @property
    def valid(self) -> bool:
        return bool(self.subgoals)


def _grid(size: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel centres of a ``size`` x ``size`` frame in the 256 px camera's coordinates."""
    c = (np.arange(size) + 0.5) * (SIZE / size) - 0.5
    return np.meshgrid(c, c, indexing="ij")


def memtable_plan(world, i: int, video: np.ndarray) -> Plan:
    """The plan for episode ``i`` of ``world`` from its generated frames ``video`` ``[F, S, S, 3]`` (uint8)."""
    last = video[-1].astype(float)
    size = last.shape[0]
    yy, xx = _grid(size)
    by, bx = world.pos[i, SLOT_BUTTON]
    on_button = (yy - by) ** 2 + (xx - bx) ** 2 <= (BUTTON_R + SIZE / size) ** 2
    changes = []
    for slot, name in CUBE_NAMES.items():
        if world.inside[i, slot] or world.covered()[i, slot]:
            continue
        d = np.linalg.norm(last - np.array(COLORS[name], float), axis=-1)
        hit = d < COLOR_TOL
        if slot == RED:
            hit &= ~on_button
        cy, cx = world.pos[i, slot]
        held = world.held[i] == slot
        if not hit.any():
            changes.append((np.inf, slot, "bin", float(world.pos[i, SLOT_BIN][0]), float(world.pos[i, SLOT_BIN][1]), held))
            continue
        w = (COLOR_TOL - d)[hit]
        ty, tx = float((yy[hit] * w).sum() / w.sum()), float((xx[hit] * w).sum() / w.sum())
        moved = float(np.hypot(ty - cy, tx - cx))
        if moved > MOVED_PX:
            changes.append((moved, slot, "target", ty, tx, held))
    centre = last[int(np.clip(np.rint((by + 0.5) * size / SIZE - 0.5), 0, size - 1)),
                  int(np.clip(np.rint((bx + 0.5) * size / SIZE - 0.5), 0, size - 1))]
    down, up = np.linalg.norm(centre - BUTTON_DOWN), np.linalg.norm(centre - BUTTON_UP)
    pressed_in_video = bool(down < up and down < COLOR_TOL)
    subgoals: list[Subgoal] = []
    why = []
    if pressed_in_video and not world.pressed[i, SLOT_BUTTON]:
        subgoals.append(Subgoal("press", "button", float(by), float(bx)))
        why.append("button pressed")
    if changes:
        _, slot, dest, ty, tx, held = max(changes, key=lambda c: c[0])
        cy, cx = world.pos[i, slot]
        if not held:
            subgoals.append(Subgoal("pick", f"{CUBE_NAMES[slot]} cube", float(cy), float(cx)))
        subgoals.append(Subgoal("place", dest, ty, tx))
        why.append(f"{CUBE_NAMES[slot]} cube {'into the bin' if dest == 'bin' else 'moved'}")
    return Plan(subgoals, ", ".join(why) if why else "nothing changes in the video")


__all__ = ["Plan", "memtable_plan"]
