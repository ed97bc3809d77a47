"""MemTable's Permanence episodes in ManiSkill3 physics, behind the subgoal-level interface of
:class:`~robosteer.envs.memtable.env.MemTableVecEnv` (so the rollout driver, planners, evaluation, SFT and RL run
unchanged).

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

ManiSkill's CPU backend runs one scene per env, so N episodes are N scenes stepped in turn.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from robosteer.coords import CoordError, Subgoal, parse_subgoal
from robosteer.envs.memtable.env import Frame
from robosteer.envs.memtable.spec import BUTTON, COLORS, CONTAINER, CUBE, EpisodeSpec
from robosteer.errors import RobosteerError

IMG = 256
TABLE_X = 0.5  # metres of table the 256 px rows span (world x, rows grow toward the robot)
TABLE_Y = 0.6  # metres the 256 px columns span (world y)
C_HALF, C_HEIGHT, C_WALL = 0.028, 0.05, 0.005
CUBE_HALF = 0.012
BUTTON_R, BUTTON_H = 0.025, 0.012
RAISED_Z = 0.09  # bottom of a raised container
RAISED_DX = -0.075  # and held this far beyond its cube (away from the camera), so the cube shows
LIFTED = 0.04  # a pick counts at this height above the table
CLOSE_STEPS, SWAP_STEPS = 20, 30
MAX_CONTAINERS = 4
ENV_ID = "RobosteerPermanence-v1"
CONTROL_TIMEOUT = 120  # control steps one primitive phase may take
HOME = (-0.3, 0.0, 0.3)  # where the gripper waits between subgoals (out of most of the camera's view)
STEP_M = 0.03  # end-effector speed, metres per control step
PLANE_Z = {"press": BUTTON_H, "pick": C_HEIGHT, "place": C_HEIGHT}  # fallback heights for back-projection


def _rotvec(q_wxyz: np.ndarray) -> np.ndarray:
    """Axis-angle of a unit quaternion (w, x, y, z)."""
    w, v = float(q_wxyz[0]), np.asarray(q_wxyz[1:], np.float64)
    if w < 0:
        w, v = -w, -v
    s = float(np.linalg.norm(v))
    if s < 1e-12:
        return np.zeros(3)
    return v / s * 2.0 * math.atan2(s, w)


def table_to_world(y: float, x: float) -> tuple[float, float]:
    return (128.0 - y) / IMG * TABLE_X, (x - 128.0) / IMG * TABLE_Y


def _import():
    try:
        import gymnasium as gym
        import mani_skill.envs  # noqa: F401  (registers ManiSkill's envs)
        import sapien
        import torch
    except ImportError as e:
        raise RobosteerError(f"ManiSkill3 is not installed ({e.name}); run `bash scripts/setup-sims.sh maniskill`"
                             " or `pip install -e '.[sims]'`") from None
    return gym, sapien, torch


_REGISTERED = False
_POOL: list[Any] = []  # scenes, reused by every ManiSkillVecEnv of the process (building one takes ~0.5 s)


def _register_scene() -> None:
    global _REGISTERED
    if _REGISTERED:
        return
    gym, sapien, torch = _import()
    from mani_skill.envs.sapien_env import BaseEnv
    from mani_skill.sensors.camera import CameraConfig
    from mani_skill.utils import sapien_utils
    from mani_skill.utils.building import actors
    from mani_skill.utils.registration import register_env
    from mani_skill.utils.scene_builder.table import TableSceneBuilder

    def container(scene: Any, name: str) -> Any:
        b = scene.create_actor_builder()
        mat = sapien.render.RenderMaterial(base_color=[0.62, 0.5, 0.38, 1.0])
        top = sapien.Pose([0, 0, C_HEIGHT - C_WALL / 2])
        b.add_box_collision(top, [C_HALF, C_HALF, C_WALL / 2], density=150)
        b.add_box_visual(top, [C_HALF, C_HALF, C_WALL / 2], material=mat)
        for sx, sy, hx, hy in ((1, 0, C_WALL / 2, C_HALF), (-1, 0, C_WALL / 2, C_HALF),
                               (0, 1, C_HALF, C_WALL / 2), (0, -1, C_HALF, C_WALL / 2)):
            p = sapien.Pose([sx * (C_HALF - C_WALL / 2), sy * (C_HALF - C_WALL / 2), C_HEIGHT / 2])
            b.add_box_collision(p, [hx, hy, C_HEIGHT / 2], density=150)
            b.add_box_visual(p, [hx, hy, C_HEIGHT / 2], material=mat)
        b.initial_pose = sapien.Pose([2, 0, 0])
        return b.build(name=name)

    @register_env(ENV_ID, max_episode_steps=100_000)
    class PermanenceScene(BaseEnv):
        SUPPORTED_ROBOTS = ["panda"]

        def __init__(self, *args: Any, **kwargs: Any):
            super().__init__(*args, robot_uids="panda", **kwargs)

        @property
        def _default_sensor_configs(self):
            pose = sapien_utils.look_at(eye=[0.28, 0.0, 0.72], target=[-0.05, 0.0, 0.0])
            return [CameraConfig("front", pose, IMG, IMG, math.radians(48), 0.01, 10)]

        def _load_agent(self, options: dict):
            super()._load_agent(options, sapien.Pose(p=[-0.615, 0, 0]))

        def _load_scene(self, options: dict):
            self.table_scene = TableSceneBuilder(self, robot_init_qpos_noise=0.0)
            self.table_scene.build()
            self.containers = [container(self.scene, f"container{i}") for i in range(MAX_CONTAINERS)]
            self.cubes = [actors.build_cube(self.scene, half_size=CUBE_HALF, color=[1, 0, 0, 1], name=f"cube{i}",
                                            initial_pose=sapien.Pose([2, 0.3 * (i + 1), 0])) for i in range(2)]
            self.button = actors.build_cylinder(self.scene, radius=BUTTON_R, half_length=BUTTON_H / 2,
                                                color=[0.85, 0.12, 0.12, 1], name="button", body_type="kinematic",
                                                initial_pose=sapien.Pose([2, -0.3, 0]))

        def _initialize_episode(self, env_idx: Any, options: dict):
            self.table_scene.initialize(env_idx)

        def evaluate(self) -> dict:
            return {}

        def _get_obs_extra(self, info: dict) -> dict:
            return {}

        def compute_dense_reward(self, obs: Any, action: Any, info: dict) -> Any:
            return torch.zeros(1)

        def compute_normalized_dense_reward(self, obs: Any, action: Any, info: dict) -> Any:
            return torch.zeros(1)

    _REGISTERED = True


UPRIGHT_Q = [0.7071068, 0.0, 0.7071068, 0.0]  # the cylinder's axis (x) turned to world z


@dataclass
class _Episode:
    spec: EpisodeSpec
    env: Any
    stage: int = 0
    status: str = "running"  # running | success | failure
    reason: str = ""
    t: int = 0
    pressed: bool = False
    held: int = -1  # container slot in the gripper
    events: list[tuple[str, int, Any]] = field(default_factory=list)
    raised: set[int] = field(default_factory=set)
    home: dict[int, tuple[float, float]] = field(default_factory=dict)  # container slot -> world xy
    inside: dict[int, int] = field(default_factory=dict)  # container slot -> cube slot under it
    last_obs: dict[str, Any] = field(default_factory=dict)
    scripted: set[int] = field(default_factory=set)  # slots an event is moving (not the robot's doing)
    swapping: bool = False
    slot_actor: dict[int, Any] = field(default_factory=dict)  # spec object slot -> scene actor
    button_xy: tuple[float, float] | None = None
    base: Any = None  # robot base position (the controller's frame)
    rotvec: Any = None  # gripper-down orientation, axis-angle
    target: Any = None  # the last commanded end-effector position


class ManiSkillVecEnv:
    """N ManiSkill Permanence episodes at the subgoal level (the MemTableVecEnv interface)."""

    def __init__(self, task: str, difficulty: str | None = None, frame_subsample: int = 5,
                 record_every: int | None = None, actor: Any = None, spec_transform: Callable | None = None):
        from robosteer.envs.registry import get_task

        if actor is not None:
            raise RobosteerError("maniskill tasks run their own grounded actor (no --actor server yet)")
        self.task = get_task(task)
        self.difficulty = self.task.check_difficulty(difficulty)
        self.frame_subsample = frame_subsample
        self.record_every = record_every
        self.spec_transform = spec_transform
        self.env_steps = 0
        self.frames_rendered = 0
        _register_scene()
        self.gym, self.sapien, self.torch = _import()

    # ------------------------------------------------------------------ scenes
    def _scene(self, k: int) -> Any:
        while len(_POOL) <= k:
            env = self.gym.make(ENV_ID, obs_mode="state", control_mode="pd_ee_pose", sim_backend="physx_cpu",
                                render_backend="cpu", num_envs=1, disable_env_checker=True)
            _POOL.append(env)
        return _POOL[k]

    def _set(self, actor: Any, x: float, y: float, z: float, q: list[float] | None = None) -> None:
        torch = self.torch
        from mani_skill.utils.structs.pose import Pose

        p = torch.tensor([[x, y, z]], dtype=torch.float32)
        pose = Pose.create_from_pq(p, torch.tensor([q or [1.0, 0, 0, 0]], dtype=torch.float32))
        actor.set_pose(pose)
        if hasattr(actor, "set_linear_velocity"):
            try:
                actor.set_linear_velocity(torch.zeros((1, 3)))
                actor.set_angular_velocity(torch.zeros((1, 3)))
            except Exception:  # kinematic bodies have no velocity to set
                pass

    def reset(self, seeds: list[int]) -> list[list[Frame]]:
        specs = [self.task.spec(s, self.difficulty) for s in seeds]
        if self.spec_transform is not None:
            specs = [self.spec_transform(sp) for sp in specs]
        self.eps: list[_Episode] = []
        self.frames: list[list[Frame]] = [[] for _ in specs]
        self.video_frames: list[list[Frame]] = [[] for _ in specs]
        self.world = _WorldView(self)
        for i, spec in enumerate(specs):
            env = self._scene(i)
            env.reset(seed=int(spec.seed))
            ep = _Episode(spec, env)
            ep.base = env.unwrapped.agent.robot.pose.p[0].numpy().astype(np.float64)
            ep.rotvec = _rotvec(env.unwrapped.agent.tcp.pose.q[0].numpy())  # gripper down, kept throughout
            ep.target = self._tcp(ep).astype(np.float64)
            self.eps.append(ep)
            self._place(ep)
            self._move(i, HOME, 1.0, tol=0.02)  # the arm out of the camera's view before the first frame
            self.frames[i].clear()
            self.video_frames[i].clear()
            ep.t = 0
            self._render(i, force=True)
            if -1 in spec.events:  # a conditioning video: the reveal plays, then the containers close
                for ev in spec.events[-1]:
                    self._event(i, ev)
                for fr in self.frames[i] + self.video_frames[i]:
                    fr.video = True
                ep.events = [("prologue", -1, -1)]
        return [list(f) for f in self.frames]

    def _place(self, ep: _Episode) -> None:
        u = ep.env.unwrapped
        cont = [k for k, o in enumerate(ep.spec.objects) if o.kind == CONTAINER]
        cubes = [k for k, o in enumerate(ep.spec.objects) if o.kind == CUBE]
        if len(cont) > MAX_CONTAINERS or len(cubes) > 2:
            raise RobosteerError(f"{ep.spec.task}: the ManiSkill scene holds {MAX_CONTAINERS} containers and 2 cubes")
        for j, actor in enumerate(u.containers):
            if j < len(cont):
                o = ep.spec.objects[cont[j]]
                wx, wy = table_to_world(o.y, o.x)
                ep.home[cont[j]] = (wx, wy)
                ep.slot_actor[cont[j]] = actor
                if o.raised:
                    ep.raised.add(cont[j])
                if o.covers >= 0:
                    ep.inside[cont[j]] = o.covers
            else:
                self._set(actor, 2.0 + 0.2 * j, 1.0, 0.0)  # parked off the table
        for j, actor in enumerate(u.cubes):
            if j < len(cubes):
                o = ep.spec.objects[cubes[j]]
                wx, wy = table_to_world(o.y, o.x)
                self._set(actor, wx, wy, CUBE_HALF)
                ep.slot_actor[cubes[j]] = actor
                rgb = np.asarray(COLORS[o.color], np.float32) / 255.0
                for comp in actor._objs[0].components:
                    if hasattr(comp, "render_shapes"):
                        for shape in comp.render_shapes:
                            for part in getattr(shape, "parts", [shape]):
                                part.material.set_base_color([*rgb.tolist(), 1.0])
            else:
                self._set(actor, 2.0, -1.0 - j, CUBE_HALF)
        btn = [k for k, o in enumerate(ep.spec.objects) if o.kind == BUTTON]
        if btn:
            o = ep.spec.objects[btn[0]]
            wx, wy = table_to_world(o.y, o.x)
            self._set(u.button, wx, wy, BUTTON_H / 2, UPRIGHT_Q)
            ep.slot_actor[btn[0]] = u.button
            ep.button_xy = (wx, wy)
        else:
            self._set(u.button, 2.0, -2.0, BUTTON_H / 2, UPRIGHT_Q)
        self._hold_raised(ep)

    def _hold_raised(self, ep: _Episode) -> None:
        for k in ep.raised:
            x, y = ep.home[k]
            self._set(ep.slot_actor[k], x + RAISED_DX, y, RAISED_Z)

    # ------------------------------------------------------------------ observation
    def _camera(self, ep: _Episode) -> dict[str, Any]:
        u = ep.env.unwrapped
        u.scene.update_render()
        cam = u.scene.sensors["front"]
        cam.capture()
        obs = cam.get_obs(rgb=True, position=True, segmentation=True)
        params = cam.get_params()
        ep.last_obs = {"rgb": obs["rgb"][0].numpy(), "position": obs["position"][0].numpy().astype(np.float32) / 1000.0,
                       "seg": obs["segmentation"][0, ..., 0].numpy(),
                       "cam2world": params["cam2world_gl"][0].numpy(), "K": params["intrinsic_cv"][0].numpy(),
                       "extrinsic": params["extrinsic_cv"][0].numpy()}
        self.frames_rendered += 1
        return ep.last_obs

    def _render(self, i: int, force: bool = False, key: bool = False) -> None:
        ep = self.eps[i]
        due_frame = force or ep.t % self.frame_subsample == 0
        due_video = self.record_every is not None and ep.t % self.record_every == 0
        if not (due_frame or due_video):
            return
        obs = self._camera(ep)
        key = key or bool(ep.raised) or ep.swapping  # the reveal, a swap
        fr = Frame(ep.t // self.frame_subsample, ep.t, obs["rgb"].copy(), key, False)
        if due_frame:
            self.frames[i].append(fr)
        if due_video:
            self.video_frames[i].append(fr)

    # ------------------------------------------------------------------ stepping
    def _tcp(self, ep: _Episode) -> np.ndarray:
        return ep.env.unwrapped.agent.tcp.pose.p[0].numpy()

    def _z(self, ep: _Episode, slot: int) -> float:
        return float(ep.slot_actor[slot].pose.p[0, 2])

    def _xy(self, ep: _Episode, slot: int) -> np.ndarray:
        return ep.slot_actor[slot].pose.p[0, :2].numpy()

    def _control(self, i: int, target: np.ndarray, grip: float) -> None:
        """One control step toward the world point ``target`` (gripper pointing down; ``grip`` 1 open, -1
        closed) through the absolute end-effector pose controller."""
        ep = self.eps[i]
        self._hold_raised(ep)
        ep.target = np.asarray(target, np.float64)
        a = np.concatenate([ep.target - ep.base, ep.rotvec, [grip]]).astype(np.float32)
        ep.env.step(self.torch.tensor(a[None]))
        ep.t += 1
        self.env_steps += 1
        self._watch(ep)
        self._render(i)

    def _move(self, i: int, target: tuple[float, float, float], grip: float, tol: float = 0.005,
              limit: int = CONTROL_TIMEOUT, speed: float = STEP_M) -> bool:
        """Straight-line motion at ``speed`` metres a step; True once within ``tol`` of ``target``."""
        ep = self.eps[i]
        goal = np.asarray(target, np.float64)
        for _ in range(limit):
            if ep.status != "running":
                return False
            cur = self._tcp(ep)
            d = goal - cur
            if np.linalg.norm(d) < tol:
                return True
            self._control(i, cur + d * min(1.0, speed / max(float(np.linalg.norm(d)), 1e-9)), grip)
        return False

    def _wait(self, i: int, grip: float, n: int) -> None:
        ep = self.eps[i]
        for _ in range(n):
            if ep.status != "running":
                return
            self._control(i, ep.target, grip)

    def _watch(self, ep: _Episode) -> None:
        """Stage bookkeeping after every control step: presses, lifts, drops."""
        if ep.status != "running":
            return
        tcp = self._tcp(ep)
        stages = ep.spec.stages
        if ep.button_xy is not None and np.hypot(*(tcp[:2] - ep.button_xy)) < BUTTON_R and tcp[2] < BUTTON_H + 0.012:
            ep.pressed = True
        for k, actor in ep.slot_actor.items():
            if ep.spec.objects[k].kind == CONTAINER and k not in ep.raised and k not in ep.scripted \
                    and self._z(ep, k) > LIFTED:
                if ep.held != k:
                    ep.held = k
                    cur = stages[ep.stage] if ep.stage < len(stages) else None
                    if cur is None or cur.verb != "pick" or cur.target != k:
                        self._fail(ep, "wrong container")
                        return
        if ep.held >= 0 and self._z(ep, ep.held) < 0.01 and ep.stage < len(stages) and stages[ep.stage].verb != "place":
            self._fail(ep, "dropped")

    def _fail(self, ep: _Episode, reason: str) -> None:
        ep.status, ep.reason = "failure", reason

    def _complete(self, i: int) -> None:
        ep = self.eps[i]
        done = ep.stage
        ep.stage += 1
        if ep.stage >= len(ep.spec.stages):
            ep.status = "success"
        for ev in ep.spec.events.get(done, ()):
            self._event(i, ev)

    def _event(self, i: int, ev: Any) -> None:
        ep = self.eps[i]
        ep.events.append((ev.kind, ev.a, ev.b))
        if ev.kind == "close":
            lowering = set(ep.raised)
            ep.raised = set()
            ep.scripted |= lowering
            for s in range(1, CLOSE_STEPS + 1):
                f = s / CLOSE_STEPS
                for k in lowering:  # over the cube first, then down
                    x, y = ep.home[k]
                    fx = min(1.0, 2 * f)
                    fz = max(0.0, 2 * f - 1)
                    self._set(ep.slot_actor[k], x + RAISED_DX * (1 - fx), y, RAISED_Z * (1 - fz) + 0.001)
                self._wait(i, -1.0, 1)
            self._wait(i, -1.0, 5)
            ep.scripted -= lowering
        elif ev.kind == "swap":
            a, b = ev.a, ev.b
            pa, pb = self._xy(ep, a).copy(), self._xy(ep, b).copy()
            ca, cb = ep.inside.get(a), ep.inside.get(b)
            ep.scripted |= {a, b}
            ep.swapping = True
            for s in range(1, SWAP_STEPS + 1):
                f = s / SWAP_STEPS
                lift = 0.06 * math.sin(math.pi * f)
                for k, p0, p1, sign, cube in ((a, pa, pb, 1, ca), (b, pb, pa, -1, cb)):
                    off = np.array([-(p1 - p0)[1], (p1 - p0)[0]]) * 0.35 * sign * math.sin(math.pi * f)
                    xy = p0 + (p1 - p0) * f + off
                    self._set(ep.slot_actor[k], float(xy[0]), float(xy[1]), lift + 0.001)
                    if cube is not None:
                        self._set(ep.slot_actor[cube], float(xy[0]), float(xy[1]), lift + CUBE_HALF)
                self._wait(i, 1.0, 1)
            ep.home[a], ep.home[b] = (float(pb[0]), float(pb[1])), (float(pa[0]), float(pa[1]))
            ep.swapping = False
            self._wait(i, 1.0, 5)
            ep.scripted -= {a, b}
        elif ev.kind == "wait":
            self._wait(i, 1.0, ev.steps)

    # ------------------------------------------------------------------ the grounded actor
    def back_project(self, i: int, y: float, x: float, plane_z: float | None = None) -> np.ndarray:
        """World point under pixel (y, x) of the latest frame: the depth (camera-frame position) image through
        the camera pose. Where the depth hits nothing, or something higher than any object on the table (the
        arm, a carried container), the pixel's ray is intersected with the plane ``z = plane_z`` instead."""
        obs = self.eps[i].last_obs
        r, c = int(round(min(max(y, 0), IMG - 1))), int(round(min(max(x, 0), IMG - 1)))
        p = obs["position"][r, c]
        if np.isfinite(p).all() and np.linalg.norm(p) > 0:
            world = (obs["cam2world"] @ np.array([p[0], p[1], p[2], 1.0]))[:3]
            if world[2] < C_HEIGHT + 0.02 or plane_z is None:
                return world
        return self.ray_plane(i, y, x, plane_z)

    def ray_plane(self, i: int, y: float, x: float, plane_z: float) -> np.ndarray:
        """Where the camera ray through pixel (y, x) meets the horizontal plane ``z = plane_z``."""
        obs = self.eps[i].last_obs
        ray_cam = np.linalg.inv(obs["K"]) @ np.array([x, y, 1.0])
        rot, t = obs["extrinsic"][:3, :3], obs["extrinsic"][:3, 3]
        origin = -rot.T @ t
        d = rot.T @ ray_cam
        s = (plane_z - origin[2]) / d[2]
        return origin + s * d

    def _execute(self, i: int, sg: Subgoal) -> None:
        ep = self.eps[i]
        y, x = sg.pixel_yx
        pt = self.back_project(i, y, x, PLANE_Z.get(sg.verb))
        stages = ep.spec.stages
        cur = stages[ep.stage] if ep.stage < len(stages) else None
        if sg.verb == "press":
            self._move(i, (pt[0], pt[1], 0.08), -1.0)
            self._move(i, (pt[0], pt[1], BUTTON_H + 0.004), -1.0, tol=0.006, limit=40)
            self._move(i, (pt[0], pt[1], 0.1), -1.0)
            if ep.status == "running" and cur is not None and cur.verb == "press" and ep.pressed:
                self._complete(i)
            ep.pressed = False
        elif sg.verb == "pick":
            top = max(float(pt[2]), 0.02)
            self._move(i, (pt[0], pt[1], top + 0.08), 1.0)
            self._move(i, (pt[0], pt[1], top - 0.012), 1.0, tol=0.004)
            self._wait(i, -1.0, 12)
            self._move(i, (pt[0], pt[1], top + 0.12), -1.0, tol=0.01)
            if ep.status == "running" and cur is not None and cur.verb == "pick" and ep.held == cur.target \
                    and self._z(ep, cur.target) > LIFTED:
                self._complete(i)
        elif sg.verb == "place":
            if ep.held < 0:
                return
            pt = self.ray_plane(i, y, x, C_HEIGHT)  # a destination: where the ray meets the height of a lid
            hold_z = self._tcp(ep)[2] - self._z(ep, ep.held)  # tcp above the container's bottom
            self._move(i, (pt[0], pt[1], 0.16), -1.0, tol=0.01)
            self._move(i, (pt[0], pt[1], hold_z + 0.004), -1.0, tol=0.006)
            self._wait(i, 1.0, 10)
            self._move(i, (pt[0], pt[1], 0.16), 1.0, tol=0.01)
            k = ep.held
            ep.held = -1
            if ep.status == "running" and cur is not None and cur.verb == "place" and cur.target == k:
                home = np.asarray(ep.home[k])
                if self._z(ep, k) < 0.01 and np.linalg.norm(self._xy(ep, k) - home) < 0.03:
                    self._complete(i)

    def step(self, subgoals: dict[int, Subgoal | str | None]) -> dict[int, list[Frame]]:
        start = {i: len(self.frames[i]) for i in subgoals}
        for i, sg in subgoals.items():
            ep = self.eps[i]
            if ep.status != "running":
                continue
            if isinstance(sg, str):
                try:
                    sg = parse_subgoal(sg, "pixel")
                except CoordError:
                    continue
            if sg is None:
                self._wait(i, 1.0, 10)
            else:
                self._execute(i, sg)
                if ep.status == "running":  # back out of the camera's view for the next decision
                    self._move(i, (*HOME[:2], max(HOME[2], float(self._tcp(ep)[2]))), -1.0 if ep.held >= 0 else 1.0,
                               tol=0.03)
            if ep.t > ep.spec.max_steps * 4 and ep.status == "running":
                self._fail(ep, "timeout")
            self._render(i, force=True)
        return {i: self.frames[i][start[i]:] for i in subgoals}

    # ------------------------------------------------------------------ per-episode info
    def done(self, i: int) -> bool:
        return self.eps[i].status != "running"

    def info(self, i: int) -> dict[str, Any]:
        ep = self.eps[i]
        stages = ep.spec.stages
        k = ep.stage
        progress = min(1.0, k / len(stages)) if stages else 1.0
        if ep.status == "success":
            progress = 1.0
        tgt = self.oracle_subgoal(i)
        return {"progress": progress, "success": ep.status == "success", "status": ep.status,
                "subgoal": stages[k].text if k < len(stages) else "",
                "grounded_subgoal": tgt.text() if tgt else "", "reason": ep.reason, "stage": k,
                "n_stages": len(stages), "max_decisions": ep.spec.max_decisions,
                "stage_verb": stages[k].verb if k < len(stages) else "", "steps": ep.t}

    def _centroid(self, i: int, actor: Any) -> tuple[float, float] | None:
        """Centroid of the actor's segmentation mask in the latest frame, over its top surface (the pixels
        within 6 mm of its highest visible point: the side faces the oblique camera also sees would pull the
        centroid toward the camera)."""
        obs = self.eps[i].last_obs
        ids = actor._objs[0].per_scene_id if hasattr(actor._objs[0], "per_scene_id") else actor.per_scene_id[0]
        mask = obs["seg"] == int(ids)
        if not mask.any():
            return None
        rows, cols = np.nonzero(mask)
        cam = obs["position"][rows, cols]
        z = (np.c_[cam, np.ones(len(cam))] @ obs["cam2world"].T)[:, 2]
        top = z >= z.max() - 0.006
        return float(rows[top].mean()), float(cols[top].mean())

    def _project(self, i: int, x: float, y: float, z: float) -> tuple[float, float]:
        obs = self.eps[i].last_obs
        p = obs["extrinsic"] @ np.array([x, y, z, 1.0])
        uvw = obs["K"] @ p[:3]
        return float(uvw[1] / uvw[2]), float(uvw[0] / uvw[2])

    def oracle_subgoal(self, i: int) -> Subgoal | None:
        ep = self.eps[i]
        if ep.stage >= len(ep.spec.stages):
            return None
        st = ep.spec.stages[ep.stage]
        obj = ep.spec.objects[st.target]
        name = {CONTAINER: "container", CUBE: "cube", BUTTON: "button"}.get(obj.kind, "object")
        if st.verb == "place":
            hx, hy = ep.home[st.target]
            y, x = self._project(i, hx, hy, C_HEIGHT)
        else:
            actor = ep.slot_actor[st.target]
            c = self._centroid(i, actor)
            if c is None:  # hidden from the camera (the arm in front): where its top projects
                p = actor.pose.p[0].numpy()
                top = C_HEIGHT if obj.kind == CONTAINER else BUTTON_H if obj.kind == BUTTON else 2 * CUBE_HALF
                c = self._project(i, float(p[0]), float(p[1]), float(p[2]) + top)
            y, x = c
        y, x = min(max(y, 0.0), IMG - 1.0), min(max(x, 0.0), IMG - 1.0)
        return Subgoal(st.verb, name, round(y, 1), round(x, 1), "pixel")

    def lookalikes(self, i: int) -> list[tuple[float, float]]:
        """What the current frame alone suggests for the current stage: every container on the table for a
        pick (closed containers look alike), the target itself otherwise."""
        ep = self.eps[i]
        if ep.stage >= len(ep.spec.stages):
            return []
        st = ep.spec.stages[ep.stage]
        if st.verb != "pick":
            o = self.oracle_subgoal(i)
            return [o.pixel_yx] if o else []
        out = []
        for k, o in enumerate(ep.spec.objects):
            if o.kind == CONTAINER:
                c = self._centroid(i, ep.slot_actor[k])
                if c is not None:
                    out.append(c)
        return out

    def instruction(self, i: int) -> str:
        return self.eps[i].spec.instruction

    @staticmethod
    def close_all() -> None:
        for env in _POOL:
            env.close()
        _POOL.clear()


class _WorldView:
    """The few World attributes episode code reads (specs, alternatives)."""

    def __init__(self, env: ManiSkillVecEnv):
        self.env = env

    @property
    def specs(self) -> list[EpisodeSpec]:
        return [ep.spec for ep in self.env.eps]

    def alternatives(self, i: int) -> list:
        return []


__all__ = ["ManiSkillVecEnv", "table_to_world"]
