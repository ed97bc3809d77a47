"""MemTable's counting, referential and imitation episodes in ManiSkill3 physics: one task adapter
(:class:`~robosteer.envs.maniskill.adapter.TaskAdapter`) for specs made of cubes, pads, a bin and buttons.

Scene (``RobosteerTabletop-v1``, on the shared table of :mod:`robosteer.envs.maniskill.scene`): up to five
3 cm cubes (dynamic), nine flat buttons, two pads and an open bin (kinematic). The MemTable spec of the same
seed places and colours them.

* **Cues** are scripted, as MemTable's are: a ``highlight`` event (the referential and imitation suites' cue)
  turns the object a glowing yellow for twice the event's MemTable steps, in control steps (three or four
  frames at the default cadence), then back; a pressed button darkens.
* **Oracle subgoal**: the centroid of the target's segmentation mask in the latest frame (pick: the cube; for
  a pick of any of several cubes, the one left on the table nearest the gripper's waiting point; press: the
  button), or for a place the zone's centre projected at the release height.
* **Grounded actor**: a subgoal's ``<y, x>`` is back-projected through the depth (position) image to a world
  point; press: above, down onto the button, up; pick: above, down around the cube (the fingers 5 cm apart),
  close, lift; place: carry
  above the point (the pixel's ray at the release height), lower, open, up.
* **Stages** follow the spec: a pick completes when an allowed cube is held 5 cm above the table (lifting
  another fails: ``wrong cube``, or ``wrong action`` when the stage was a press); a place when the cube rests
  on the target pad or inside the bin; a press when the fingertips reach the target button's top inside its
  rim. In a strict spec touching any other button fails (``wrong button``, or ``pressed too early`` when the
  stage was a pick or place); a held cube that falls before its place is ``dropped``.
* **Key frames**: those showing a glow, and the first frame after a stage the spec marks ``key`` completes
  (a counting repetition done).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from robosteer.coords import Subgoal
from robosteer.envs.maniskill.adapter import Episode
from robosteer.envs.maniskill.scene import IMG, UPRIGHT_Q, TableSceneAdapter, box_actor, set_color, table_to_world
from robosteer.envs.maniskill.vec_env import import_maniskill
from robosteer.envs.memtable.spec import BIN, BUTTON, COLORS, CUBE, PAD
from robosteer.errors import RobosteerError

ENV_ID = "RobosteerTabletop-v1"
CUBE_HALF = 0.015
BUTTON_R, BUTTON_H = 0.025, 0.012
PAD_HALF, PAD_H = 0.035, 0.004
BIN_HALF, BIN_H, BIN_WALL = 0.045, 0.03, 0.005
PLACE_Z = 0.03  # a place's destination: where the pixel's ray meets this height (the bin's rim)
LIFTED = 0.05  # a pick counts when the cube's centre is this high
LIMITS = {CUBE: 5, BUTTON: 9, PAD: 2, BIN: 1}
BUTTON_RGB, PRESSED_RGB, GLOW_RGB = (0.85, 0.12, 0.12), (0.32, 0.05, 0.05), (1.0, 0.93, 0.35)
PAD_RGB, BIN_RGB = (0.35, 0.62, 0.38), (0.45, 0.45, 0.52)
AJAR = 0.4  # the gripper's opening while it goes down around a cube: 5 cm (fully open, 8 cm, its fingers can
# land on a neighbouring cube or the bin's wall)
PLANE_Z = {"press": BUTTON_H, "pick": 2 * CUBE_HALF, "place": PLACE_Z}  # fallback heights for back-projection
NAMES = {CUBE: "cube", BUTTON: "button", PAD: "pad", BIN: "bin"}


def _load(env: Any, scene: Any) -> None:
    from mani_skill.utils.building import actors

    _, sapien, _ = import_maniskill()
    env.cubes = [actors.build_cube(scene, half_size=CUBE_HALF, color=[1, 0, 0, 1], name=f"cube{i}",
                                   initial_pose=sapien.Pose([2, 0.2 * (i + 1), 0])) for i in range(LIMITS[CUBE])]
    env.buttons = [actors.build_cylinder(scene, radius=BUTTON_R, half_length=BUTTON_H / 2, color=[*BUTTON_RGB, 1],
                                         name=f"button{i}", body_type="kinematic",
                                         initial_pose=sapien.Pose([2.5, 0.2 * i, 0])) for i in range(LIMITS[BUTTON])]
    env.pads = [box_actor(scene, f"pad{i}", [((0, 0, PAD_H / 2), (PAD_HALF, PAD_HALF, PAD_H / 2))], PAD_RGB,
                          kinematic=True) for i in range(LIMITS[PAD])]
    w = BIN_HALF - BIN_WALL / 2
    walls = [((sx * w, sy * w, BIN_H / 2), (hx, hy, BIN_H / 2))
             for sx, sy, hx, hy in ((1, 0, BIN_WALL / 2, BIN_HALF), (-1, 0, BIN_WALL / 2, BIN_HALF),
                                    (0, 1, BIN_HALF, BIN_WALL / 2), (0, -1, BIN_HALF, BIN_WALL / 2))]
    env.bins = [box_actor(scene, "bin0", [((0, 0, PAD_H / 2), (BIN_HALF, BIN_HALF, PAD_H / 2)), *walls], BIN_RGB,
                          kinematic=True)]


@dataclass
class _State:
    """A tabletop episode's scene state (the adapter's ``ep.state``)."""

    slot_actor: dict[int, Any] = field(default_factory=dict)  # spec object slot -> scene actor
    xy: dict[int, tuple[float, float]] = field(default_factory=dict)  # fixed objects' world xy (buttons, zones)
    held: int = -1  # cube slot in the gripper
    touched: int = -1  # the target button, touched during the current press
    pressed: set[int] = field(default_factory=set)  # buttons done (darkened)
    binned: set[int] = field(default_factory=set)  # cubes in the bin
    glowing: bool = False
    key_pending: bool = False


class TabletopAdapter(TableSceneAdapter):
    """The tabletop scene (see the module docstring); ``maniskill/<Task>`` mixes it with MemTable's counting,
    referential and imitation tasks, which make the episode specs."""

    env_id = ENV_ID
    load = staticmethod(_load)
    plane = PLANE_Z
    max_object_z = BIN_H + 0.02

    # ------------------------------------------------------------------ layout
    def begin(self, ep: Episode) -> None:
        ep.state = st = _State()
        u, spec = ep.u, ep.spec
        pools = {CUBE: u.cubes, BUTTON: u.buttons, PAD: u.pads, BIN: u.bins}
        used = {k: 0 for k in pools}
        for slot, o in enumerate(spec.objects):
            if o.kind not in pools:
                raise RobosteerError(f"{spec.task}: the ManiSkill tabletop scene has no {o.kind!r} objects "
                                     "(cubes, buttons, pads and a bin)")
            if used[o.kind] >= LIMITS[o.kind]:
                raise RobosteerError(f"{spec.task}: the ManiSkill tabletop scene holds {LIMITS[o.kind]} "
                                     f"{NAMES[o.kind]}s")
            actor = pools[o.kind][used[o.kind]]
            used[o.kind] += 1
            st.slot_actor[slot] = actor
            wx, wy = table_to_world(o.y, o.x)
            if o.kind == CUBE:
                on_pad = any(p.kind == PAD and abs(p.y - o.y) < 1 and abs(p.x - o.x) < 1 for p in spec.objects)
                ep.set_pose(actor, wx, wy, CUBE_HALF + (PAD_H if on_pad else 0.0) + 0.001)
                set_color(actor, COLORS[o.color or "blue"])
            elif o.kind == BUTTON:
                ep.set_pose(actor, wx, wy, BUTTON_H / 2, UPRIGHT_Q)
                set_color(actor, BUTTON_RGB)
                st.xy[slot] = (wx, wy)
            else:
                ep.set_pose(actor, wx, wy, 0.0)
                st.xy[slot] = (wx, wy)
        for kind, pool in pools.items():  # the rest parked off the table
            for j, actor in enumerate(pool[used[kind]:]):
                if kind == BUTTON:
                    ep.set_pose(actor, 2.5, 0.2 * j, BUTTON_H / 2, UPRIGHT_Q)
                else:
                    ep.set_pose(actor, 2.0 + 0.2 * j, 1.0 + kind, CUBE_HALF if kind == CUBE else 0.0)

    def prologue(self, ep: Episode) -> None:
        st = ep.state
        for ev in ep.spec.events.get(-1, ()):
            if ev.kind == "highlight":
                actor = st.slot_actor[ev.a]
                set_color(actor, GLOW_RGB)
                st.glowing = True
                ep.wait(1.0, 2 * ev.steps)
                set_color(actor, self._rgb(ep, ev.a))
                st.glowing = False
            elif ev.kind == "wait":
                ep.wait(1.0, ev.steps)
            else:
                raise RobosteerError(f"{ep.spec.task}: the ManiSkill tabletop scene plays highlight and wait "
                                     f"events, not {ev.kind!r}")
        if ep.spec.events.get(-1):  # on to the next frame: the first decision sees the cue over
            fs = ep.vec.frame_subsample
            ep.wait(1.0, fs - ep.t % fs)
        if ep.spec.video:
            ep.mark_video()

    @staticmethod
    def _rgb(ep: Episode, slot: int) -> Any:
        o = ep.spec.objects[slot]
        if o.kind == CUBE:
            return COLORS[o.color or "blue"]
        return PRESSED_RGB if slot in ep.state.pressed else BUTTON_RGB

    def key_frame(self, ep: Episode) -> bool:
        st = ep.state
        if st is None:
            return False
        if st.key_pending:
            st.key_pending = False
            return True
        return st.glowing

    def holding(self, ep: Episode) -> bool:
        return ep.state.held >= 0

    def after_stage(self, ep: Episode, done: int) -> None:
        if ep.spec.stages[done].key:
            ep.state.key_pending = True

    # ------------------------------------------------------------------ state
    @staticmethod
    def _pos(ep: Episode, slot: int) -> np.ndarray:
        return ep.state.slot_actor[slot].pose.p[0].numpy()

    @staticmethod
    def _allowed(stage: Any) -> tuple[int, ...]:
        return tuple(stage.any_of) or (stage.target,)

    def _in_zone(self, ep: Episode, cube: int, zone: int) -> bool:
        p = self._pos(ep, cube)
        zx, zy = ep.state.xy[zone]
        if ep.spec.objects[zone].kind == BIN:
            inner = BIN_HALF - BIN_WALL
            return abs(p[0] - zx) < inner and abs(p[1] - zy) < inner and p[2] < BIN_H + 2 * CUBE_HALF  # or on one
        return abs(p[0] - zx) < PAD_HALF and abs(p[1] - zy) < PAD_HALF and p[2] < PAD_H + CUBE_HALF + 0.01

    def watch(self, ep: Episode) -> None:
        """Stage bookkeeping after every control step: touches, lifts, drops."""
        st, spec, cur = ep.state, ep.spec, ep.current
        if cur is None:
            return
        tcp = ep.tcp()
        if tcp[2] < BUTTON_H + 0.012:
            for k, (bx, by) in st.xy.items():
                if spec.objects[k].kind == BUTTON and np.hypot(tcp[0] - bx, tcp[1] - by) < BUTTON_R:
                    if cur.verb == "press" and cur.target == k:
                        st.touched = k
                    elif spec.strict:
                        ep.fail("wrong button" if cur.verb == "press" else "pressed too early")
                        return
        for k, actor in st.slot_actor.items():
            if spec.objects[k].kind == CUBE and k not in st.binned and k != st.held \
                    and float(actor.pose.p[0, 2]) > LIFTED:
                st.held = k
                if cur.verb != "pick" or k not in self._allowed(cur):
                    ep.fail("wrong cube" if cur.verb == "pick" else "wrong action")
                    return
        if st.held >= 0 and cur.verb != "place" and float(self._pos(ep, st.held)[2]) < CUBE_HALF + 0.01:
            ep.fail("dropped")

    # ------------------------------------------------------------------ the grounded actor
    def execute(self, ep: Episode, sg: Subgoal, pt: np.ndarray) -> None:
        st, cur = ep.state, ep.current
        y, x = sg.pixel_yx
        if sg.verb == "press":
            ep.move((pt[0], pt[1], 0.08), -1.0)
            ep.move((pt[0], pt[1], BUTTON_H + 0.004), -1.0, tol=0.006, limit=40)
            ep.move((pt[0], pt[1], 0.1), -1.0)
            if ep.running and cur.verb == "press" and st.touched == cur.target:
                st.pressed.add(cur.target)
                set_color(st.slot_actor[cur.target], PRESSED_RGB)
                ep.complete()
            st.touched = -1
        elif sg.verb == "pick":
            if st.held >= 0:
                return
            top = max(float(pt[2]), CUBE_HALF)
            ep.move((pt[0], pt[1], top + 0.08), AJAR)
            ep.move((pt[0], pt[1], max(top - CUBE_HALF, 0.01)), AJAR, tol=0.004)
            ep.wait(-1.0, 12)
            ep.move((pt[0], pt[1], top + 0.12), -1.0, tol=0.01)
            if ep.running and cur.verb == "pick" and st.held in self._allowed(cur) \
                    and float(self._pos(ep, st.held)[2]) > LIFTED:
                ep.complete()
            elif st.held < 0:
                ep.wait(1.0, 5)  # nothing in the gripper: open again
        elif sg.verb == "place":
            if st.held < 0:
                return
            pt = ep.ray_plane(y, x, PLACE_Z)
            hold = ep.tcp()[2] - float(self._pos(ep, st.held)[2])  # tcp above the cube's centre
            ep.move((pt[0], pt[1], 0.16), -1.0, tol=0.01)
            ep.move((pt[0], pt[1], hold + CUBE_HALF + PLACE_Z / 2), -1.0, tol=0.006)
            ep.wait(1.0, 10)
            ep.move((pt[0], pt[1], 0.16), 1.0, tol=0.01)
            k, st.held = st.held, -1
            inside = cur.verb == "place" and self._in_zone(ep, k, cur.target)
            if inside and ep.spec.objects[cur.target].kind == BIN:
                st.binned.add(k)
            if ep.running and inside:
                ep.complete()

    # ------------------------------------------------------------------ the oracle
    def _pick_slot(self, ep: Episode) -> int:
        """The stage's cube, or for an any-of pick the allowed one left on the table nearest the waiting point."""
        cur, st = ep.current, ep.state
        free = [j for j in self._allowed(cur) if j not in st.binned]
        if not cur.any_of or not free:
            return cur.target
        hx, hy = self.home[:2]
        return min(free, key=lambda j: (round(float(np.hypot(*(self._pos(ep, j)[:2] - (hx, hy)))), 4), j))

    def _pixel(self, ep: Episode, slot: int) -> tuple[float, float]:
        o = ep.spec.objects[slot]
        if o.kind in (PAD, BIN):
            return ep.project(*ep.state.xy[slot], PLACE_Z)
        actor = ep.state.slot_actor[slot]
        c = ep.centroid(actor)
        if c is None:  # hidden from the camera (the arm in front): where its top projects
            p = actor.pose.p[0].numpy()
            c = ep.project(float(p[0]), float(p[1]), float(p[2]) + (CUBE_HALF if o.kind == CUBE else BUTTON_H / 2))
        return c

    @staticmethod
    def _clamp(y: float, x: float) -> tuple[float, float]:
        return min(max(y, 0.0), IMG - 1.0), min(max(x, 0.0), IMG - 1.0)

    def oracle(self, ep: Episode) -> Subgoal | None:
        cur = ep.current
        if cur is None:
            return None
        slot = self._pick_slot(ep) if cur.verb == "pick" else cur.target
        y, x = self._clamp(*self._pixel(ep, slot))
        name = "cube" if cur.verb in ("pick", "place") else "button"
        return Subgoal(cur.verb, name, round(y, 1), round(x, 1), "pixel")

    def lookalikes(self, ep: Episode) -> list[tuple[float, float]]:
        """What the current frame alone suggests for the current stage: every cube on the table of the target's
        colour for a pick, every button not yet pressed for a press, the zone for a place."""
        cur, st, objs = ep.current, ep.state, ep.spec.objects
        if cur.verb == "place":
            return [self._clamp(*self._pixel(ep, cur.target))]
        want = objs[cur.target]
        out = []
        for k, o in enumerate(objs):
            if o.kind != want.kind or (o.kind == CUBE and (o.color != want.color or k in st.binned)) \
                    or (o.kind == BUTTON and k in st.pressed):
                continue
            c = ep.centroid(st.slot_actor[k])
            if c is not None:
                out.append(c)
        return out

    def alternatives(self, ep: Episode) -> list[tuple[str, str, float, float]]:
        """The spec's other subgoals the current frame cannot tell from the right one, placed in this frame
        (a cube already binned stands for another still on the table)."""
        cur, st, objs = ep.current, ep.state, ep.spec.objects
        out = []
        for verb, j in cur.alternatives:
            if verb == "pick" and (j in st.binned or j == st.held):
                free = [q for q, o in enumerate(objs) if o.kind == CUBE and q not in st.binned and q != st.held]
                if not free:
                    continue
                j = free[0]
            y, x = self._clamp(*self._pixel(ep, j))
            out.append((verb, "cube" if verb in ("pick", "place") else NAMES[objs[j].kind], y, x))
        return out


__all__ = ["TabletopAdapter"]
