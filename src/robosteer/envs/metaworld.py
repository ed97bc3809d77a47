"""MetaWorld v3 at the control level, as "Lightweight Adaptation of Pretrained Robot Manipulation Systems" evaluates it (its video planner conditions on a camera frame
and a goal frame; success within the step budget).

``MetaWorldEnv(task, camera, image_size)`` wraps ``gymnasium.make("Meta-World/MT1", ...)``:

* an episode is its seed: ``reset(seed=s)`` sets goal variation ``s mod 50`` of the 50 that ``metaworld.MT1(task,
  seed=s // 50)`` draws (MT1 would draw a random one at every reset, making an episode depend on what ran
  before) and seeds the env with ``s``, so seed ``s`` is the same episode whatever ran before it (a test
  checks), one env serves every seed, and seeds 0-49 are the 50 variations MT1 gives with seed 0 while every
  further block of 50 seeds is another 50 layouts (the initial state is the variation alone: the env's own seed
  changes nothing at reset), so training seeds from 50 on never repeat an evaluation seed's layout;
* observations ``{"image": uint8 [S, S, 3] upright, "state": float32 [39]}``; MetaWorld's offscreen frames
  come out upside down on Linux (Farama-Foundation/Metaworld#516), so they are flipped vertically;
* fast rendering: shadow map size 0 before the first render, shadows and reflections off in the scene
  (about 5x faster at 128 px on a CPU, measured in ENVIRONMENT-NOTES.md);
* ``expert()``: MetaWorld's scripted policy for the task; ``goal_frame(seed)``: the expert's last frame of that
  seed's episode (what a goal-conditioned planner is shown);
* ``evaluate_grid``: tasks x cameras x seeds, success within ``max_steps`` (500, MetaWorld's own budget),
  per-task Wilson intervals.

Requires the ``sims`` extra (``pip install -e ".[sims]"``; ``MUJOCO_GL=egl`` for headless rendering, which
this module sets when unset).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from robosteer.envs.task import EpisodeBatch
from robosteer.errors import RobosteerError

CAMERAS = ("corner", "corner2", "corner3")
MAX_STEPS = 500  # MetaWorld's max_path_length


N_VARIATIONS = 50  # goal variations MT1 draws per seed


_VARIATIONS: dict[tuple[str, int], list[Any]] = {}


def variations(task: str, block: int) -> list[Any]:
    """The 50 goal variations ``metaworld.MT1(task, seed=block)`` draws (cached; a block costs one env build and
    50 resets)."""
    key = (task, int(block))
    if key not in _VARIATIONS:
        import metaworld

        _VARIATIONS[key] = list(metaworld.MT1(task, seed=int(block)).train_tasks)
    return _VARIATIONS[key]


def _import() -> tuple[Any, Any]:
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        import gymnasium as gym
        import metaworld  # noqa: F401  (registers Meta-World/*)
        from metaworld.policies import ENV_POLICY_MAP
    except ImportError as e:
        raise RobosteerError(f"MetaWorld is not installed ({e.name}); run `bash scripts/setup-sims.sh metaworld` or "
                             "`pip install -e '.[sims]'`") from None
    return gym, ENV_POLICY_MAP


def tasks() -> list[str]:
    """Every MetaWorld v3 task with a scripted expert."""
    return sorted(_import()[1])


def check_task(task: str) -> str:
    names = tasks()
    if task not in names:
        from robosteer.registry import did_you_mean

        raise RobosteerError(f"unknown MetaWorld task {task!r}{did_you_mean(task, names)}")
    return task


class MetaWorldEnv:
    """One MetaWorld task seen from one camera (see the module docstring)."""

    def __init__(self, task: str = "button-press-v3", camera: str = "corner", image_size: int = 128,
                 render: bool = True, max_steps: int = MAX_STEPS):
        self.gym, self._policies = _import()
        self.task = check_task(task)
        if camera not in CAMERAS:
            from robosteer.registry import did_you_mean

            raise RobosteerError(f"unknown MetaWorld camera {camera!r}{did_you_mean(camera, list(CAMERAS))}")
        if image_size < 16 or max_steps < 1:
            raise RobosteerError("image_size must be >= 16 and max_steps >= 1")
        self.camera, self.image_size, self.render, self.max_steps = camera, image_size, render, max_steps
        self.env: Any = None
        self.steps = 0
        self._scene_fast = False
        self._renderers: dict[Any, Any] = {}
        self.lazy_frames = False  # True: observations carry no frame; frame() renders one when asked

    def _make(self, seed: int) -> Any:
        kw: dict[str, Any] = dict(env_name=self.task, seed=seed, disable_env_checker=True)
        if self.render:
            kw.update(render_mode="rgb_array", width=self.image_size, height=self.image_size, camera_name=self.camera)
        env = self.gym.make("Meta-World/MT1", **kw)
        if self.render:
            env.unwrapped.model.vis.quality.shadowsize = 0
        return env

    def _frame(self) -> np.ndarray | None:
        if not self.render:
            return None
        # gymnasium makes a viewer's GL context current only when it creates it, so with several envs alive a
        # render would draw this env's scene with the last-created env's context (its meshes and textures):
        # wrong frames as soon as that env holds another task. Make ours current first.
        viewer = self.env.unwrapped.mujoco_renderer._get_viewer("rgb_array")
        viewer.make_context_current()
        img = self.env.render()
        if not self._scene_fast:  # the renderer's scene exists after the first render
            import mujoco

            viewer.scn.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            viewer.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
            self._scene_fast = True
            img = self.env.render()
        return np.ascontiguousarray(img[::-1])  # upright

    def frame(self) -> np.ndarray:
        """The current upright frame (also when ``lazy_frames`` leaves it out of the observations)."""
        if not self.render:
            raise RobosteerError("this MetaWorldEnv was made with render=False")
        return self._frame()

    def _obs(self, state: np.ndarray) -> dict[str, Any]:
        obs: dict[str, Any] = {"state": np.asarray(state, np.float32)}
        if self.lazy_frames:
            return obs
        frame = self._frame()
        if frame is not None:
            obs["image"] = frame
        return obs

    def reset(self, seed: int) -> tuple[dict[str, Any], dict[str, Any]]:
        from metaworld.wrappers import RandomTaskSelectWrapper

        if int(seed) < 0:
            raise RobosteerError(f"MetaWorld seeds are >= 0, got {seed}")
        if self.env is None:
            self.env = self._make(0)  # the 50 goal variations of MT1 with seed 0
            self._scene_fast = False
        w = self.env
        while not isinstance(w, RandomTaskSelectWrapper):
            w = w.env
        w.toggle_sample_tasks_on_reset(False)
        w.unwrapped.set_task(variations(self.task, int(seed) // N_VARIATIONS)[int(seed) % N_VARIATIONS])
        state, info = self.env.reset(seed=int(seed))
        self.steps = 0
        self.seed = int(seed)
        return self._obs(state), {"success": False, **info}

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        """-> obs, reward, terminated (success), truncated (step budget), info."""
        if self.env is None:
            raise RobosteerError("call reset(seed) before step()")
        a = np.clip(np.asarray(action, np.float32), -1.0, 1.0)
        state, reward, _term, _trunc, info = self.env.step(a)
        self.steps += 1
        success = bool(info.get("success", 0.0))
        return self._obs(state), float(reward), success, self.steps >= self.max_steps and not success, info

    def snapshot(self) -> dict[str, Any]:
        """The episode's full state (MuJoCo's integration state and MetaWorld's own counters), for
        :meth:`restore`: what lets an expert look ahead from here and leave the episode as it was."""
        import mujoco

        u = self.env.unwrapped
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        st = np.empty(mujoco.mj_stateSize(u.model, spec))
        mujoco.mj_getState(u.model, u.data, st, spec)
        return {"mj": st, "path": u.curr_path_length, "prev": np.copy(u._prev_obs), "steps": self.steps,
                "last": None if u._last_stable_obs is None else np.copy(u._last_stable_obs)}

    def restore(self, snap: dict[str, Any]) -> None:
        import mujoco

        u = self.env.unwrapped
        mujoco.mj_setState(u.model, u.data, snap["mj"], mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_forward(u.model, u.data)
        u.curr_path_length, u._prev_obs, self.steps = snap["path"], np.copy(snap["prev"]), snap["steps"]
        u._last_stable_obs = snap["last"]

    def expert_lookahead(self, max_steps: int = 300, frames: int | None = None) -> tuple[bool, np.ndarray]:
        """The scripted expert run from the current state (at most ``max_steps`` steps or to success) and the
        episode put back as it was: (success, uint8 frames from the current one: every step's, ``[T + 1, S, S,
        3]``, or with ``frames = K`` only K evenly spaced from the current one to the last, ``[K, S, S, 3]``,
        rendered from states kept along an unrendered run: a few per cent of a rendered one's cost)."""
        import warnings

        snap = self.snapshot()
        u = self.env.unwrapped
        pol = self.expert()
        states = [snap]
        ok = False
        try:
            u.curr_path_length = 0
            obs = np.copy(snap["last"]) if snap["last"] is not None else u._get_obs()
            for _ in range(max_steps):
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", UserWarning)
                    a = np.clip(np.asarray(pol.get_action(obs), np.float32), -1.0, 1.0)
                obs, _r, _t, _tr, info = u.step(a)
                states.append(self.snapshot())
                if info.get("success", 0.0):
                    ok = True
                    break
            pick = range(len(states)) if frames is None else np.linspace(0, len(states) - 1, frames).astype(int)
            out = []
            for k in pick:
                self.restore(states[int(k)])
                out.append(self._frame())
        finally:
            self.restore(snap)
        return ok, np.stack(out)

    def expert(self) -> Any:
        """MetaWorld's scripted policy: ``expert().get_action(state) -> action [4]``."""
        return self._policies[self.task]()

    def camera_model(self, size: int | None = None) -> "Camera":
        """This env's camera as a pinhole model for ``size`` px upright frames (default: its own size)."""
        import mujoco

        u = self.env.unwrapped
        cid = mujoco.mj_name2id(u.model, mujoco.mjtObj.mjOBJ_CAMERA, self.camera)
        size = self.image_size if size is None else int(size)
        f = 0.5 * size / np.tan(np.deg2rad(u.model.cam_fovy[cid]) / 2)
        return Camera(u.data.cam_xpos[cid].copy(), u.data.cam_xmat[cid].reshape(3, 3).copy(), float(f), size)

    def project(self, points: np.ndarray) -> np.ndarray:
        """World points ``[P, 3]`` -> float32 ``[P, 2]``: their (y, x) positions in this env's upright frames,
        scaled to [-1, 1] over the frame (MuJoCo's pinhole camera; the rows mirrored as the frames are)."""
        uv, _ = self.camera_model().to_pixels(points)
        return (uv[:, ::-1] / (self.image_size - 1) * 2.0 - 1.0).astype(np.float32)

    def object_geom(self) -> int:
        """The visible geom nearest to the task's object position in MetaWorld's observation (``state[4:7]``):
        the part a policy acts on (the button, the door's handle, the wrench's handle)."""
        u = self.env.unwrapped
        obj = np.asarray(u._get_curr_obs_combined_no_goal()[4:7], np.float64)  # no side effect, unlike _get_obs
        visible = np.nonzero(u.model.geom_group < 3)[0]  # groups MuJoCo renders by default
        hand = {i for i in range(u.model.nbody) if _below(u.model, i, "hand")}
        visible = np.array([g for g in visible if u.model.geom_bodyid[g] not in hand and u.model.geom_bodyid[g] != 0])
        return int(visible[np.argmin(np.linalg.norm(u.data.geom_xpos[visible] - obj, axis=1))])

    def depth_and_mask(self, size: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """MuJoCo's depth (metres along the view axis) and the object's segmentation mask (:meth:`object_geom`)
        from this env's camera, upright, ``size`` px (default: its own size): float32 ``[S, S]``, bool ``[S, S]``."""
        import mujoco

        u = self.env.unwrapped
        size = self.image_size if size is None else int(size)
        key = ("depth", size)
        r = self._renderers.get(key)
        if r is None:
            r = self._renderers[key] = mujoco.Renderer(u.model, size, size)
        r.enable_depth_rendering()
        r.update_scene(u.data, camera=self.camera)
        depth = np.ascontiguousarray(r.render()[::-1], np.float32)
        r.disable_depth_rendering()
        r.enable_segmentation_rendering()
        r.update_scene(u.data, camera=self.camera)
        seg = r.render()[::-1]
        r.disable_segmentation_rendering()
        mask = (seg[..., 0] == self.object_geom()) & (seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM))
        return depth, np.ascontiguousarray(mask)

    def scene(self, state: np.ndarray) -> np.ndarray:
        """The task's object, its goal and the gripper (MetaWorld's observation: ``[4:7]``, ``[36:39]``,
        ``[0:3]``) projected into the frame: float32 ``[3, 2]``, the gripper last."""
        st = np.asarray(state, np.float64)
        return self.project(np.stack([st[4:7], st[36:39], st[0:3]]))

    def goal_frame(self, seed: int) -> np.ndarray:
        """The expert's last frame of episode ``seed`` (its success frame when it succeeds)."""
        ep = run_episode(self, seed, expert_policy(self), keep_frames=False)
        return ep.last_frame

    def close(self) -> None:
        for r in self._renderers.values():
            r.close()
        self._renderers = {}
        if self.env is not None:
            self.env.close()
            self.env = None


def _below(model: Any, body: int, name: str) -> bool:
    """Whether ``body`` is the body called ``name`` or inside it."""
    import mujoco

    root = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
    while body > 0:
        if body == root:
            return True
        body = int(model.body_parentid[body])
    return False


@dataclass
class Camera:
    """A MuJoCo camera as a pinhole model of upright ``size`` px frames: ``pos`` its world position, ``rot``
    its axes as columns (MuJoCo's ``cam_xmat``: it looks down its -z axis), ``f`` the focal length in pixels.
    Pixel coordinates are ``(col, row)`` with pixel centres at integers; frames are mirrored in rows as
    MetaWorld's upright frames are."""

    pos: np.ndarray
    rot: np.ndarray
    f: float
    size: int

    def to_pixels(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points ``[P, 3]`` -> ``(uv [P, 2], depth [P])``."""
        pc = (np.asarray(points, np.float64) - self.pos) @ self.rot
        depth = np.maximum(-pc[:, 2], 1e-6)
        half = 0.5 * self.size
        uv = np.stack([half + self.f * pc[:, 0] / depth - 0.5, half + self.f * pc[:, 1] / depth - 0.5], 1)
        return uv, depth

    def from_pixels(self, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """The inverse of :meth:`to_pixels`: pixels ``[P, 2]`` at ``depth`` ``[P]`` -> world points ``[P, 3]``."""
        uv = np.asarray(uv, np.float64)
        d = np.asarray(depth, np.float64)
        half = 0.5 * self.size
        pc = np.stack([(uv[:, 0] + 0.5 - half) * d / self.f, (uv[:, 1] + 0.5 - half) * d / self.f, -d], 1)
        return self.pos + pc @ self.rot.T


def expert_policy(env: MetaWorldEnv) -> Callable[[dict[str, Any]], np.ndarray]:
    import warnings

    pol = env.expert()

    def act(obs: dict[str, Any]) -> np.ndarray:
        with warnings.catch_warnings():  # MetaWorld's experts warn that their gains exceed the action bounds
            warnings.simplefilter("ignore", UserWarning)
            return pol.get_action(obs["state"])

    return act


@dataclass
class Episode:
    task: str
    camera: str
    seed: int
    success: bool
    steps: int
    last_frame: Any = None
    frames: list[np.ndarray] | None = None


def run_episode(env: MetaWorldEnv, seed: int, policy: Callable[[dict[str, Any]], np.ndarray],
                keep_frames: bool = False) -> Episode:
    obs, _ = env.reset(seed)
    frames = [obs["image"]] if keep_frames and "image" in obs else None
    success = False
    while True:
        obs, _r, success, truncated, _info = env.step(policy(obs))
        if frames is not None and "image" in obs:
            frames.append(obs["image"])
        if success or truncated:
            break
    return Episode(env.task, env.camera, seed, success, env.steps, obs.get("image"), frames)


def evaluate_grid(task_names: list[str], cameras: tuple[str, ...] = CAMERAS, seeds: list[int] | None = None,
                  image_size: int = 128, render: bool = True, max_steps: int = MAX_STEPS,
                  progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """The expert over tasks x cameras x seeds (that paper's grid: 3 cameras x 25 seeds); per-task success with
    Wilson 95% intervals and every episode's outcome."""
    from robosteer.eval.stats import wilson

    seeds = list(range(25)) if seeds is None else seeds
    for t in task_names:
        check_task(t)
    t0 = time.perf_counter()
    episodes, per_task = [], {}
    for t in task_names:
        ok = 0
        for cam in cameras:
            env = MetaWorldEnv(t, cam, image_size, render, max_steps)
            try:
                for s in seeds:
                    ep = run_episode(env, s, expert_policy(env))
                    episodes.append({"task": t, "camera": cam, "seed": s, "success": ep.success, "steps": ep.steps})
                    ok += ep.success
                    if progress:
                        progress(1)
            finally:
                env.close()
        n = len(cameras) * len(seeds)
        lo, hi = wilson(ok, n)
        per_task[t] = {"episodes": n, "successes": ok, "success_rate": ok / n, "success_ci95": [lo, hi]}
    return {"tasks": per_task, "cameras": list(cameras), "seeds": [seeds[0], seeds[-1]] if seeds else [],
            "image_size": image_size, "rendered": render, "max_steps": max_steps, "episodes": episodes,
            "wall_s": time.perf_counter() - t0}


def installed() -> bool:
    """Whether MetaWorld can be imported here (a machine that only trains on collected videos needs not)."""
    import importlib.util

    return importlib.util.find_spec("metaworld") is not None


def check_name(task: str) -> str:
    """:func:`check_task` where MetaWorld is installed; elsewhere only the name's form (``name-vN``), so that
    videos collected on one machine train on another without the simulator."""
    if installed():
        return check_task(task)
    import re

    if not re.fullmatch(r"[a-z0-9]+(-[a-z0-9]+)*-v[0-9]+", task):
        raise RobosteerError(f"{task!r} is not a MetaWorld task name (like button-press-v3)")
    return task


def instruction(task: str) -> str:
    """A language instruction for a MetaWorld task (its name without the version: ``button-press-v3`` ->
    ``button press``), what a language-conditioned policy is given."""
    return check_name(task).rsplit("-v", 1)[0].replace("-", " ")


class MetaWorldBatch(EpisodeBatch):
    """``N`` MetaWorld episodes (one env each, its seed its initial state) in the shape of
    :class:`robosteer.envs.memtable.goal.GoalEnv`: ``n``, ``done``, ``success``, ``t``, ``instructions``,
    ``observe(idx)`` and ``step(actions[N, 4])``, so :func:`robosteer.vla.rollout.run_policy` and
    :func:`~robosteer.vla.rollout.run_expert` drive MetaWorld as they drive MemTable-Goal. MuJoCo steps one env
    at a time; the batch is for the policy. Episodes end on success or at ``max_steps``."""

    def __init__(self, tasks: list[str], seeds: list[int], camera: str = "corner", image_size: int = 64,
                 max_steps: int = MAX_STEPS, lazy_frames: bool = False):
        if len(tasks) != len(seeds) or not tasks:
            raise RobosteerError(f"MetaWorldBatch needs one task per seed, got {len(tasks)} and {len(seeds)}")
        self.envs = [_take(t, camera, image_size, max_steps) for t in tasks]
        for e in self.envs:  # lazy: frames rendered only when observe() asks (a policy that reads few of them)
            e.lazy_frames = lazy_frames
        self.lazy_frames = lazy_frames
        self.instructions = [instruction(t) for t in tasks]
        self.obs = [e.reset(int(sd))[0] for e, sd in zip(self.envs, seeds)]
        self.n = len(self.envs)
        self._done = np.zeros(self.n, bool)
        self._success = np.zeros(self.n, bool)

    def observe(self, idx: "np.ndarray | list[int] | None" = None) -> np.ndarray:
        """uint8 ``[len(idx), S, S, 3]``: the current frames of episodes ``idx`` (default: those running)."""
        idx = np.nonzero(~self._done)[0] if idx is None else np.asarray(idx, np.int64)
        if self.lazy_frames:
            return np.stack([self.envs[int(i)].frame() for i in idx])
        return np.stack([self.obs[int(i)]["image"] for i in idx])

    def states(self, idx: "np.ndarray | list[int]") -> list[np.ndarray]:
        return [self.obs[int(i)]["state"] for i in idx]

    def scene(self, idx: "np.ndarray | list[int]") -> np.ndarray:
        """float32 ``[len(idx), 3, 2]``: object, goal and gripper in each frame (:meth:`MetaWorldEnv.scene`)."""
        return np.stack([self.envs[int(i)].scene(self.obs[int(i)]["state"]) for i in idx])

    def step(self, actions: np.ndarray) -> np.ndarray:
        """Step every running episode with its row of ``actions`` ``[N, 4]``; returns the mask that stepped."""
        a = np.asarray(actions, float)
        if a.shape != (self.n, 4):
            raise RobosteerError(f"MetaWorldBatch.step takes actions [N={self.n}, 4], got {tuple(a.shape)}")
        act = ~self._done
        for i in np.nonzero(act)[0]:
            self.obs[i], _r, ok, truncated, _ = self.envs[i].step(a[i])
            self._success[i] |= ok
            self._done[i] = ok or truncated
        return act

    def close(self) -> None:
        """Hand the envs back to the pool the next batch takes from (building one costs about a second and
        ~115 MB, most of it the renderer), keeping at most :data:`POOL_SIZE` per kind and closing the rest."""
        for e in self.envs:
            free = _POOL.setdefault((e.task, e.camera, e.image_size, e.max_steps), [])
            if len(free) < POOL_SIZE:
                free.append(e)
            else:
                e.close()
        self.envs = []

    def __enter__(self) -> "MetaWorldBatch":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


POOL_SIZE = 16  # idle envs kept per (task, camera, size, budget)
_POOL: dict[tuple[str, str, int, int], list[MetaWorldEnv]] = {}


def release_pool() -> None:
    """Close every idle env the batches keep for reuse (each holds its renderers' memory)."""
    for free in _POOL.values():
        for e in free:
            e.close()
    _POOL.clear()


def _take(task: str, camera: str, image_size: int, max_steps: int) -> MetaWorldEnv:
    free = _POOL.get((task, camera, image_size, max_steps))
    return free.pop() if free else MetaWorldEnv(task, camera, image_size, True, max_steps)


class MetaWorldBatchExpert:
    """MetaWorld's scripted policies for a :class:`MetaWorldBatch`: ``act() -> [N, 4]`` (zeros where done)."""

    def __init__(self, env: MetaWorldBatch):
        self.env = env
        self.policies = [expert_policy(e) for e in env.envs]

    def act(self) -> np.ndarray:
        out = np.zeros((self.env.n, 4))
        for i in np.nonzero(~self.env.done)[0]:
            out[i] = self.policies[i](self.env.obs[i])
        return out


__all__ = ["CAMERAS", "Camera", "N_VARIATIONS", "variations", "MetaWorldBatch", "MetaWorldBatchExpert", "MetaWorldEnv", "run_episode", "evaluate_grid",
           "expert_policy", "installed", "check_name", "instruction", "release_pool", "tasks"]
