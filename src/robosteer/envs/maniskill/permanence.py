"""MemTable's Permanence episodes in ManiSkill3 physics: the first task adapter
(:class:`~robosteer.envs.maniskill.adapter.TaskAdapter`), run by
:class:`~robosteer.envs.maniskill.vec_env.AdapterVecEnv` behind the subgoal-level interface of
:class:`~robosteer.envs.memtable.env.MemTableVecEnv`.

Scene (``RobosteerPermanence-v1``): ManiSkill's table and a Panda (``pd_ee_delta_pos``), up to four containers
(a lid and four walls, open at the bottom, light enough to lift), two cubes and a flat button, seen by a
256x256 front camera (RGB, depth as camera-frame positions, per-actor segmentation). The MemTable spec of the
same seed places them: its 256 px table maps onto a 0.5 m x 0.6 m patch in front of the robot.

* **Events** are scripted motions, as MemTable's are: raised containers hover over their cubes (the reveal)
  until the button is pressed, then lower over them (``close``); a ``swap`` lifts two containers, carries them
  (and the cubes inside) along arcs to each other's place and sets them down. Only the robot's grasps, lifts,
  carries and presses are simulated contact.
* **Oracle subgoal**: the centroid of the target's segmentation mask in the latest frame (press: the button;
  pick: the container; place: the container's home, projected into the image).
* **Grounded actor**: a subgoal's ``<y, x>`` is back-projected through the depth (position) image of the latest
  frame and the camera pose to a world point; the primitive runs a scripted end-effector controller (press:
  above, down to the button, up; pick: above, down around the container's top, close, lift; place: carry
  above the point, lower, open, up).
* **Stages** follow the spec: a press counts when the fingertips reach the button's top inside its rim; a pick
  completes when the target container is 4 cm above the table (lifting another fails: ``wrong container``; a
  container that slips out of the grasp: ``dropped``); a place completes when the container rests on the table
  within 3 cm of its home.
* **Progress** (the dense reward): the fraction of stages done, as in MemTable.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from robosteer.coords import Subgoal
from robosteer.envs.maniskill.adapter import Episode
from robosteer.envs.maniskill.scene import IMG, UPRIGHT_Q, TableSceneAdapter, box_actor, set_color, table_to_world
from robosteer.envs.maniskill.vec_env import import_maniskill
from robosteer.envs.memtable.spec import BUTTON, COLORS, CONTAINER, CUBE
from robosteer.errors import RobosteerError

C_HALF, C_HEIGHT, C_WALL = 0.028, 0.05, 0.005
CUBE_HALF = 0.012
BUTTON_R, BUTTON_H = 0.025, 0.012
RAISED_Z = 0.09  # bottom of a raised container
RAISED_DX = -0.075  # and held this far beyond its cube (away from the camera), so the cube shows
LIFTED = 0.04  # a pick counts at this height above the table
CLOSE_STEPS, SWAP_STEPS = 20, 30
MAX_CONTAINERS = 4
ENV_ID = "RobosteerPermanence-v1"
PLANE_Z = {"press": BUTTON_H, "pick": C_HEIGHT, "place": C_HEIGHT}  # fallback heights for back-projection


def _load(env: Any, scene: Any) -> None:
    """The Permanence scene's actors: containers (a lid and four walls, open at the bottom), cubes, a button."""
    from mani_skill.utils.building import actors

    _, sapien, _ = import_maniskill()
    w = C_HALF - C_WALL / 2
    walls = [((sx * w, sy * w, C_HEIGHT / 2), (hx, hy, C_HEIGHT / 2))
             for sx, sy, hx, hy in ((1, 0, C_WALL / 2, C_HALF), (-1, 0, C_WALL / 2, C_HALF),
                                    (0, 1, C_HALF, C_WALL / 2), (0, -1, C_HALF, C_WALL / 2))]
    lid = ((0.0, 0.0, C_HEIGHT - C_WALL / 2), (C_HALF, C_HALF, C_WALL / 2))
    env.containers = [box_actor(scene, f"container{i}", [lid, *walls], (0.62, 0.5, 0.38))
                      for i in range(MAX_CONTAINERS)]
    env.cubes = [actors.build_cube(scene, half_size=CUBE_HALF, color=[1, 0, 0, 1], name=f"cube{i}",
                                   initial_pose=sapien.Pose([2, 0.3 * (i + 1), 0])) for i in range(2)]
    env.button = actors.build_cylinder(scene, radius=BUTTON_R, half_length=BUTTON_H / 2, color=[0.85, 0.12, 0.12, 1],
                                       name="button", body_type="kinematic", initial_pose=sapien.Pose([2, -0.3, 0]))


@dataclass
class _State:
    """A Permanence episode's scene state (the adapter's ``ep.state``)."""

    pressed: bool = False
    held: int = -1  # container slot in the gripper
    events: list[tuple[str, int, Any]] = field(default_factory=list)
    raised: set[int] = field(default_factory=set)
    home: dict[int, tuple[float, float]] = field(default_factory=dict)  # container slot -> world xy
    inside: dict[int, int] = field(default_factory=dict)  # container slot -> cube slot under it
    scripted: set[int] = field(default_factory=set)  # slots an event is moving (not the robot's doing)
    swapping: bool = False
    slot_actor: dict[int, Any] = field(default_factory=dict)  # spec object slot -> scene actor
    button_xy: tuple[float, float] | None = None


class PermanenceAdapter(TableSceneAdapter):
    """The Permanence scene (see the module docstring); the task classes of ``maniskill/<Task>`` mix it with
    MemTable's Permanence tasks, which make the episode specs."""

    env_id = ENV_ID
    load = staticmethod(_load)
    plane = PLANE_Z
    max_object_z = C_HEIGHT + 0.02

    # ------------------------------------------------------------------ layout
    def begin(self, ep: Episode) -> None:
        ep.state = st = _State()
        u, spec = ep.u, ep.spec
        cont = [k for k, o in enumerate(spec.objects) if o.kind == CONTAINER]
        cubes = [k for k, o in enumerate(spec.objects) if o.kind == CUBE]
        if len(cont) > MAX_CONTAINERS or len(cubes) > 2:
            raise RobosteerError(f"{spec.task}: the ManiSkill scene holds {MAX_CONTAINERS} containers and 2 cubes")
        for j, actor in enumerate(u.containers):
            if j < len(cont):
                o = spec.objects[cont[j]]
                wx, wy = table_to_world(o.y, o.x)
                st.home[cont[j]] = (wx, wy)
                st.slot_actor[cont[j]] = actor
                if o.raised:
                    st.raised.add(cont[j])
                if o.covers >= 0:
                    st.inside[cont[j]] = o.covers
            else:
                ep.set_pose(actor, 2.0 + 0.2 * j, 1.0, 0.0)  # parked off the table
        for j, actor in enumerate(u.cubes):
            if j < len(cubes):
                o = spec.objects[cubes[j]]
                wx, wy = table_to_world(o.y, o.x)
                ep.set_pose(actor, wx, wy, CUBE_HALF)
                st.slot_actor[cubes[j]] = actor
                set_color(actor, COLORS[o.color])
            else:
                ep.set_pose(actor, 2.0, -1.0 - j, CUBE_HALF)
        btn = [k for k, o in enumerate(spec.objects) if o.kind == BUTTON]
        if btn:
            o = spec.objects[btn[0]]
            wx, wy = table_to_world(o.y, o.x)
            ep.set_pose(u.button, wx, wy, BUTTON_H / 2, UPRIGHT_Q)
            st.slot_actor[btn[0]] = u.button
            st.button_xy = (wx, wy)
        else:
            ep.set_pose(u.button, 2.0, -2.0, BUTTON_H / 2, UPRIGHT_Q)
        self.before_control(ep)

    def prologue(self, ep: Episode) -> None:
        if -1 in ep.spec.events:  # a conditioning video: the reveal plays, then the containers close
            for ev in ep.spec.events[-1]:
                self._event(ep, ev)
            ep.mark_video()
            ep.state.events = [("prologue", -1, -1)]

    def before_control(self, ep: Episode) -> None:
        """Raised containers hover over their cubes until the button closes them."""
        st = ep.state
        for k in st.raised:
            x, y = st.home[k]
            ep.set_pose(st.slot_actor[k], x + RAISED_DX, y, RAISED_Z)

    def key_frame(self, ep: Episode) -> bool:
        return bool(ep.state.raised) or ep.state.swapping  # the reveal, a swap

    def holding(self, ep: Episode) -> bool:
        return ep.state.held >= 0

    # ------------------------------------------------------------------ state
    @staticmethod
    def _z(ep: Episode, slot: int) -> float:
        return float(ep.state.slot_actor[slot].pose.p[0, 2])

    @staticmethod
    def _xy(ep: Episode, slot: int) -> np.ndarray:
        return ep.state.slot_actor[slot].pose.p[0, :2].numpy()

    def watch(self, ep: Episode) -> None:
        """Stage bookkeeping after every control step: presses, lifts, drops."""
        st = ep.state
        tcp = ep.tcp()
        stages = ep.spec.stages
        if st.button_xy is not None and np.hypot(*(tcp[:2] - st.button_xy)) < BUTTON_R and tcp[2] < BUTTON_H + 0.012:
            st.pressed = True
        for k in st.slot_actor:
            if ep.spec.objects[k].kind == CONTAINER and k not in st.raised and k not in st.scripted \
                    and self._z(ep, k) > LIFTED:
                if st.held != k:
                    st.held = k
                    cur = ep.current
                    if cur is None or cur.verb != "pick" or cur.target != k:
                        ep.fail("wrong container")
                        return
        if st.held >= 0 and self._z(ep, st.held) < 0.01 and ep.stage < len(stages) and stages[ep.stage].verb != "place":
            ep.fail("dropped")

    def after_stage(self, ep: Episode, done: int) -> None:
        for ev in ep.spec.events.get(done, ()):
            self._event(ep, ev)

    def _event(self, ep: Episode, ev: Any) -> None:
        st = ep.state
        st.events.append((ev.kind, ev.a, ev.b))
        if ev.kind == "close":
            lowering = set(st.raised)
            st.raised = set()
            st.scripted |= lowering
            for s in range(1, CLOSE_STEPS + 1):
                f = s / CLOSE_STEPS
                for k in lowering:  # over the cube first, then down
                    x, y = st.home[k]
                    fx = min(1.0, 2 * f)
                    fz = max(0.0, 2 * f - 1)
                    ep.set_pose(st.slot_actor[k], x + RAISED_DX * (1 - fx), y, RAISED_Z * (1 - fz) + 0.001)
                ep.wait(-1.0, 1)
            ep.wait(-1.0, 5)
            st.scripted -= lowering
        elif ev.kind == "swap":
            a, b = ev.a, ev.b
            pa, pb = self._xy(ep, a).copy(), self._xy(ep, b).copy()
            ca, cb = st.inside.get(a), st.inside.get(b)
            st.scripted |= {a, b}
            st.swapping = True
            for s in range(1, SWAP_STEPS + 1):
                f = s / SWAP_STEPS
                lift = 0.06 * math.sin(math.pi * f)
                for k, p0, p1, sign, cube in ((a, pa, pb, 1, ca), (b, pb, pa, -1, cb)):
                    off = np.array([-(p1 - p0)[1], (p1 - p0)[0]]) * 0.35 * sign * math.sin(math.pi * f)
                    xy = p0 + (p1 - p0) * f + off
                    ep.set_pose(st.slot_actor[k], float(xy[0]), float(xy[1]), lift + 0.001)
                    if cube is not None:
                        ep.set_pose(st.slot_actor[cube], float(xy[0]), float(xy[1]), lift + CUBE_HALF)
                ep.wait(1.0, 1)
            st.home[a], st.home[b] = (float(pb[0]), float(pb[1])), (float(pa[0]), float(pa[1]))
            st.swapping = False
            ep.wait(1.0, 5)
            st.scripted -= {a, b}
        elif ev.kind == "wait":
            ep.wait(1.0, ev.steps)

    # ------------------------------------------------------------------ the grounded actor
    def execute(self, ep: Episode, sg: Subgoal, pt: np.ndarray) -> None:
        st = ep.state
        y, x = sg.pixel_yx
        cur = ep.current
        if sg.verb == "press":
            ep.move((pt[0], pt[1], 0.08), -1.0)
            ep.move((pt[0], pt[1], BUTTON_H + 0.004), -1.0, tol=0.006, limit=40)
            ep.move((pt[0], pt[1], 0.1), -1.0)
            if ep.running and cur is not None and cur.verb == "press" and st.pressed:
                ep.complete()
            st.pressed = False
        elif sg.verb == "pick":
            top = max(float(pt[2]), 0.02)
            ep.move((pt[0], pt[1], top + 0.08), 1.0)
            ep.move((pt[0], pt[1], top - 0.012), 1.0, tol=0.004)
            ep.wait(-1.0, 12)
            ep.move((pt[0], pt[1], top + 0.12), -1.0, tol=0.01)
            if ep.running and cur is not None and cur.verb == "pick" and st.held == cur.target \
                    and self._z(ep, cur.target) > LIFTED:
                ep.complete()
        elif sg.verb == "place":
            if st.held < 0:
                return
            pt = ep.ray_plane(y, x, C_HEIGHT)  # a destination: where the ray meets the height of a lid
            hold_z = ep.tcp()[2] - self._z(ep, st.held)  # tcp above the container's bottom
            ep.move((pt[0], pt[1], 0.16), -1.0, tol=0.01)
            ep.move((pt[0], pt[1], hold_z + 0.004), -1.0, tol=0.006)
            ep.wait(1.0, 10)
            ep.move((pt[0], pt[1], 0.16), 1.0, tol=0.01)
            k = st.held
            st.held = -1
            if ep.running and cur is not None and cur.verb == "place" and cur.target == k:
                home = np.asarray(st.home[k])
                if self._z(ep, k) < 0.01 and np.linalg.norm(self._xy(ep, k) - home) < 0.03:
                    ep.complete()

    # ------------------------------------------------------------------ the oracle
    def oracle(self, ep: Episode) -> Subgoal | None:
        st = ep.current
        if st is None:
            return None
        obj = ep.spec.objects[st.target]
        name = {CONTAINER: "container", CUBE: "cube", BUTTON: "button"}.get(obj.kind, "object")
        if st.verb == "place":
            hx, hy = ep.state.home[st.target]
            y, x = ep.project(hx, hy, C_HEIGHT)
        else:
            actor = ep.state.slot_actor[st.target]
            c = ep.centroid(actor)
            if c is None:  # hidden from the camera (the arm in front): where its top projects
                p = actor.pose.p[0].numpy()
                top = C_HEIGHT if obj.kind == CONTAINER else BUTTON_H if obj.kind == BUTTON else 2 * CUBE_HALF
                c = ep.project(float(p[0]), float(p[1]), float(p[2]) + top)
            y, x = c
        y, x = min(max(y, 0.0), IMG - 1.0), min(max(x, 0.0), IMG - 1.0)
        return Subgoal(st.verb, name, round(y, 1), round(x, 1), "pixel")

    def lookalikes(self, ep: Episode) -> list[tuple[float, float]]:
        """What the current frame alone suggests for the current stage: every container on the table for a
        pick (closed containers look alike), the target itself otherwise."""
        st = ep.current
        if st.verb != "pick":
            o = self.oracle(ep)
            return [o.pixel_yx] if o else []
        out = []
        for k, o in enumerate(ep.spec.objects):
            if o.kind == CONTAINER:
                c = ep.centroid(ep.state.slot_actor[k])
                if c is not None:
                    out.append(c)
        return out


__all__ = ["PermanenceAdapter", "table_to_world"]
