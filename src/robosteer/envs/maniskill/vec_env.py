"""N episodes of a ManiSkill3 task adapter at the subgoal level, behind the interface of
:class:`~robosteer.envs.memtable.env.MemTableVecEnv` (so the rollout driver, planners, evaluation, SFT and RL run
unchanged). The adapter (:mod:`robosteer.envs.maniskill.adapter`) knows the task's scene, verbs, stages and
oracle; this module runs the episodes: one scene per episode (ManiSkill's CPU backend runs one scene per env,
so N episodes are N scenes stepped in turn, kept in a pool per env id), the camera, the absolute end-effector
pose controller, the frame cadence, the return to the home pose between subgoals, the timeout, and the
geometry of the latest frame (back-projection through the position image, projection, segmentation
centroids).
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

from robosteer.coords import CoordError, Subgoal, parse_subgoal
from robosteer.envs.maniskill.adapter import Episode, TaskAdapter
from robosteer.envs.memtable.env import Frame
from robosteer.envs.memtable.spec import EpisodeSpec
from robosteer.errors import RobosteerError

CONTROL_TIMEOUT = 120  # control steps one primitive phase may take
STEP_M = 0.03  # end-effector speed, metres per control step


def rotvec(q_wxyz: np.ndarray) -> np.ndarray:
    """Axis-angle of a unit quaternion (w, x, y, z)."""
    import math

    w, v = float(q_wxyz[0]), np.asarray(q_wxyz[1:], np.float64)
    if w < 0:
        w, v = -w, -v
    s = float(np.linalg.norm(v))
    if s < 1e-12:
        return np.zeros(3)
    return v / s * 2.0 * math.atan2(s, w)


def import_maniskill():
    try:
        import gymnasium as gym
        import mani_skill.envs  # noqa: F401  (registers ManiSkill's envs)
        import sapien
        import torch
    except ImportError as e:
        raise RobosteerError(f"ManiSkill3 is not installed ({e.name}); run `bash scripts/setup-sims.sh maniskill`"
                             " or `pip install -e '.[sims]'`") from None
    return gym, sapien, torch


_POOLS: dict[str, list[Any]] = {}  # env id -> scenes, reused by every AdapterVecEnv of the process
_REGISTERED: set[str] = set()  # adapter classes whose register_env ran


class AdapterVecEnv:
    """N episodes of a task adapter at the subgoal level (the MemTableVecEnv interface)."""

    def __init__(self, task: str, difficulty: str | None = None, frame_subsample: int = 5,
                 record_every: int | None = None, actor: Any = None, spec_transform: Callable | None = None):
        from robosteer.envs.registry import get_task

        if actor is not None:
            raise RobosteerError("maniskill tasks run their own grounded actor (no --actor server yet)")
        self.task = get_task(task)
        if not isinstance(self.task, TaskAdapter):
            raise RobosteerError(f"{task} is not a ManiSkill3 task adapter (subclass "
                                 "robosteer.envs.maniskill.adapter.TaskAdapter)")
        self.adapter: TaskAdapter = self.task
        self.difficulty = self.task.check_difficulty(difficulty)
        self.frame_subsample = frame_subsample
        self.record_every = record_every
        self.spec_transform = spec_transform
        self.env_steps = 0
        self.frames_rendered = 0
        self.gym, self.sapien, self.torch = import_maniskill()
        key = f"{type(self.adapter).__module__}.{type(self.adapter).__qualname__}"
        if key not in _REGISTERED:
            self.adapter.register_env()
            _REGISTERED.add(key)
        if self.adapter.env_id not in self.gym.registry:
            from robosteer.registry import did_you_mean

            known = [k for k in self.gym.registry if "-v" in k]
            raise RobosteerError(f"{self.task.name}: ManiSkill does not know env id {self.adapter.env_id!r}"
                                 f"{did_you_mean(self.adapter.env_id, known)} (register it in the adapter's "
                                 "register_env)")
        self.img = int(self.adapter.image_size)

    # ------------------------------------------------------------------ scenes
    def _scene(self, k: int) -> Any:
        pool = _POOLS.setdefault(self.adapter.env_id, [])
        while len(pool) <= k:
            kw = dict(obs_mode="state", control_mode="pd_ee_pose", sim_backend="physx_cpu", render_backend="cpu",
                      num_envs=1, disable_env_checker=True)
            kw.update(self.adapter.make_kwargs)
            pool.append(self.gym.make(self.adapter.env_id, **kw))
        return pool[k]

    def set_pose(self, actor: Any, x: float, y: float, z: float, q: list[float] | None = None) -> None:
        """Teleport ``actor`` (at rest) to ``(x, y, z)`` with orientation ``q`` (w, x, y, z; default upright)."""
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
        specs: list[EpisodeSpec] = [self.task.spec(s, self.difficulty) for s in seeds]
        if self.spec_transform is not None:
            specs = [self.spec_transform(sp) for sp in specs]
        self.eps: list[Episode] = []
        self.frames: list[list[Frame]] = [[] for _ in specs]
        self.video_frames: list[list[Frame]] = [[] for _ in specs]
        self.world = _WorldView(self)
        for i, spec in enumerate(specs):
            env = self._scene(i)
            env.reset(seed=int(spec.seed))
            ep = Episode(self, i, spec, env)
            ep.base = ep.u.agent.robot.pose.p[0].numpy().astype(np.float64)
            ep.rotvec = rotvec(ep.u.agent.tcp.pose.q[0].numpy())  # gripper down, kept throughout
            ep.target = ep.tcp().astype(np.float64)
            self.eps.append(ep)
            self.adapter.begin(ep)
            self.move(i, self.adapter.home, 1.0, tol=0.02)  # the arm out of the camera's view before the first frame
            self.frames[i].clear()
            self.video_frames[i].clear()
            ep.t = 0
            self._render(i, force=True)
            self.adapter.prologue(ep)
        return [list(f) for f in self.frames]

    def mark_video(self, i: int) -> None:
        for fr in self.frames[i] + self.video_frames[i]:
            fr.video = True

    # ------------------------------------------------------------------ observation
    def _camera(self, ep: Episode) -> dict[str, Any]:
        u = ep.u
        u.scene.update_render()
        cam = u.scene.sensors.get(self.adapter.camera)
        if cam is None:
            raise RobosteerError(f"{self.task.name}: the env has no camera {self.adapter.camera!r} (its sensors: "
                                 f"{', '.join(u.scene.sensors) or 'none'}); set the adapter's camera")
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
        key = key or self.adapter.key_frame(ep)
        fr = Frame(ep.t // self.frame_subsample, ep.t, obs["rgb"].copy(), key, False)
        if due_frame:
            self.frames[i].append(fr)
        if due_video:
            self.video_frames[i].append(fr)

    # ------------------------------------------------------------------ stepping
    def control(self, i: int, target: np.ndarray, grip: float) -> None:
        """One control step toward the world point ``target`` (gripper pointing down; ``grip`` 1 open, -1
        closed) through the absolute end-effector pose controller."""
        ep = self.eps[i]
        self.adapter.before_control(ep)
        ep.target = np.asarray(target, np.float64)
        a = np.concatenate([ep.target - ep.base, ep.rotvec, [grip]]).astype(np.float32)
        ep.env.step(self.torch.tensor(a[None]))
        ep.t += 1
        self.env_steps += 1
        if ep.running:
            self.adapter.watch(ep)
        self._render(i)

    def move(self, i: int, target: tuple[float, float, float], grip: float, tol: float = 0.005,
             limit: int | None = None, speed: float | None = None) -> bool:
        """Straight-line motion at ``speed`` metres a step; True once within ``tol`` of ``target``."""
        ep = self.eps[i]
        goal = np.asarray(target, np.float64)
        speed = STEP_M if speed is None else speed
        for _ in range(CONTROL_TIMEOUT if limit is None else limit):
            if not ep.running:
                return False
            cur = ep.tcp()
            d = goal - cur
            if np.linalg.norm(d) < tol:
                return True
            self.control(i, cur + d * min(1.0, speed / max(float(np.linalg.norm(d)), 1e-9)), grip)
        return False

    def wait(self, i: int, grip: float, n: int) -> None:
        ep = self.eps[i]
        for _ in range(n):
            if not ep.running:
                return
            self.control(i, ep.target, grip)

    def complete(self, i: int) -> None:
        ep = self.eps[i]
        if not ep.running:
            return
        done = ep.stage
        ep.stage += 1
        if ep.stage >= len(ep.spec.stages):
            ep.status = "success"
        self.adapter.after_stage(ep, done)

    # ------------------------------------------------------------------ geometry of the latest frame
    def back_project(self, i: int, y: float, x: float, plane_z: float | None = None) -> np.ndarray:
        """World point under pixel (y, x) of the latest frame: the depth (camera-frame position) image through
        the camera pose. Where the depth hits nothing, or something higher than any target on the table (the
        arm, a carried object: above the adapter's ``max_object_z``), the pixel's ray is intersected with the
        plane ``z = plane_z`` instead."""
        obs = self.eps[i].last_obs
        r, c = int(round(min(max(y, 0), self.img - 1))), int(round(min(max(x, 0), self.img - 1)))
        p = obs["position"][r, c]
        if np.isfinite(p).all() and np.linalg.norm(p) > 0:
            world = (obs["cam2world"] @ np.array([p[0], p[1], p[2], 1.0]))[:3]
            if world[2] < self.adapter.max_object_z or plane_z is None:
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

    def project(self, i: int, x: float, y: float, z: float) -> tuple[float, float]:
        """The pixel (y, x) of world point (x, y, z) in the latest frame's camera."""
        obs = self.eps[i].last_obs
        p = obs["extrinsic"] @ np.array([x, y, z, 1.0])
        uvw = obs["K"] @ p[:3]
        return float(uvw[1] / uvw[2]), float(uvw[0] / uvw[2])

    def centroid(self, i: int, actor: Any) -> tuple[float, float] | None:
        """Centroid of the actor's segmentation mask in the latest frame, over its top surface (the pixels
        within 6 mm of its highest visible point: the side faces an oblique camera also sees would pull the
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

    # ------------------------------------------------------------------ the subgoal level
    def step(self, subgoals: dict[int, Subgoal | str | None]) -> dict[int, list[Frame]]:
        start = {i: len(self.frames[i]) for i in subgoals}
        home = self.adapter.home
        for i, sg in subgoals.items():
            ep = self.eps[i]
            if not ep.running:
                continue
            if isinstance(sg, str):
                try:
                    sg = parse_subgoal(sg, "pixel")
                except CoordError:
                    continue
            if sg is None:
                self.wait(i, 1.0, 10)
            else:
                if sg.verb in self.adapter.verbs:
                    y, x = sg.pixel_yx
                    self.adapter.execute(ep, sg, self.back_project(i, y, x, self.adapter.plane_z(sg.verb)))
                if ep.running:  # back out of the camera's view for the next decision
                    self.move(i, (*home[:2], max(home[2], float(ep.tcp()[2]))),
                              -1.0 if self.adapter.holding(ep) else 1.0, tol=0.03)
            if ep.t > ep.spec.max_steps * 4 and ep.running:
                ep.fail("timeout")
            self._render(i, force=True)
        return {i: self.frames[i][start[i]:] for i in subgoals}

    # ------------------------------------------------------------------ per-episode info
    def done(self, i: int) -> bool:
        return not self.eps[i].running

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

    def oracle_subgoal(self, i: int) -> Subgoal | None:
        ep = self.eps[i]
        if ep.current is None:
            return None
        sg = self.adapter.oracle(ep)
        if sg is not None:
            y, x = sg.pixel_yx
            if not (0 <= y < self.img and 0 <= x < self.img):
                raise RobosteerError(f"{self.task.name}: the oracle's subgoal {sg.text()!r} lies outside the "
                                     f"{self.img}x{self.img} image; clamp it or project a visible point")
        return sg

    def lookalikes(self, i: int) -> list[tuple[float, float]]:
        ep = self.eps[i]
        return self.adapter.lookalikes(ep) if ep.current is not None else []

    def instruction(self, i: int) -> str:
        return self.eps[i].spec.instruction

    @staticmethod
    def close_all() -> None:
        for pool in _POOLS.values():
            for env in pool:
                env.close()
        _POOLS.clear()


class _WorldView:
    """The few World attributes episode code reads (specs, alternatives)."""

    def __init__(self, env: AdapterVecEnv):
        self.env = env

    @property
    def specs(self) -> list[EpisodeSpec]:
        return [ep.spec for ep in self.env.eps]

    def alternatives(self, i: int) -> list:
        ep = self.env.eps[i]
        return self.env.adapter.alternatives(ep) if ep.current is not None else []


__all__ = ["AdapterVecEnv", "import_maniskill", "rotvec"]
