"""The task adapter protocol: what a ManiSkill3 memory task supplies so that robosteer's planners, memory, SFT,
RL and evaluation run on it (through :class:`robosteer.envs.maniskill.vec_env.AdapterVecEnv`).

An adapter is a task (a registry entry, like MemTable's) that also knows its physics. It supplies:

* ``env_id`` (a ManiSkill3 env id; :meth:`TaskAdapter.register_env` registers it if the adapter's module owns
  the scene) and ``make_kwargs`` (robosteer adds ``obs_mode="state"``, ``control_mode="pd_ee_pose"`` and the CPU
  backends); the robot is a Panda-like arm with an end-effector pose controller;
* ``camera``: the sensor uid whose RGB, position (depth) image and segmentation the planner and the grounded
  actor read (``image_size`` its pixels);
* :meth:`~TaskAdapter.make_spec`: the episode of a seed as an :class:`~robosteer.envs.memtable.spec.EpisodeSpec`
  (instruction, stages with their verbs, targets and texts, objects by slot, decision budget): what the SFT
  builder, the evaluator and the planners' prompts read, as on MemTable;
* :meth:`~TaskAdapter.begin`: lay the scene out for that spec (privileged state allowed);
* :meth:`~TaskAdapter.execute`: one subgoal of an accepted verb, from its pixel and the world point
  back-projected under it, through the handle's scripted end-effector primitives (``ep.move``, ``ep.wait``);
* :meth:`~TaskAdapter.watch`: after every control step, stage completions and failures (``ep.complete()``,
  ``ep.fail(reason)``);
* :meth:`~TaskAdapter.oracle`: the current stage's grounded subgoal from privileged state, in camera pixels;
* optionally ``lookalikes``, ``alternatives`` (what the memoryless planner guesses among), ``after_stage``
  (scripted events between stages), ``prologue`` (a conditioning video), ``before_control`` (objects held
  kinematically), ``key_frame``, ``holding``, ``plane_z``.

Robosteer supplies the rest from it: one scene per episode, the frame cadence, the return to the home pose
between subgoals, the timeout, progress and success, the info dict, the subgoal-level ``step``, and the
geometry on the :class:`Episode` handle (back-projection through the position image, ray-plane intersection,
projection, segmentation centroids). ``--task some.module:AdapterClass`` names an adapter a user's module
defines (see :func:`robosteer.envs.registry.get_task`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from robosteer.coords import Subgoal
from robosteer.envs.memtable.spec import EpisodeSpec, Stage
from robosteer.envs.task import Task


class TaskAdapter(Task):
    """Base class of a ManiSkill3 task adapter (see the module docstring for the protocol)."""

    simulator: str = "maniskill"
    oracle_stages: frozenset[str] = frozenset()  # stage verbs the oracle drives by default (need no memory)
    env_id: str = ""
    make_kwargs: dict[str, Any] = {}
    camera: str = "front"
    image_size: int = 256  # the camera's pixels (square)
    verbs: tuple[str, ...] = ("press", "pick", "place")
    home: tuple[float, float, float] = (-0.3, 0.0, 0.3)  # where the gripper waits between subgoals
    max_object_z: float = 0.07  # back-projection: depth above this is the arm or a carried object, not a target
    max_lockstep: int = 8  # a ManiSkill scene per episode (about 70 MB each): at most this many per process

    # ------------------------------------------------------------------ the physics
    def register_env(self) -> None:
        """Register ``env_id`` with ManiSkill if this adapter's module owns the scene (called once before the
        first ``gym.make``; an env ManiSkill already knows needs nothing)."""

    def begin(self, ep: "Episode") -> None:
        """Lay the scene out for ``ep.spec`` (after ``env.reset(seed=spec.seed)``)."""
        raise NotImplementedError(f"{type(self).__name__} must define begin()")

    def prologue(self, ep: "Episode") -> None:
        """After the first frame: scripted motions the episode opens with (``ep.mark_video()`` makes them a
        conditioning video)."""

    def execute(self, ep: "Episode", sg: Subgoal, point: np.ndarray) -> None:
        """Run subgoal ``sg`` (pixel ``sg.pixel_yx``; ``point``: the world point under it)."""
        raise NotImplementedError(f"{type(self).__name__} must define execute()")

    def watch(self, ep: "Episode") -> None:
        """After every control step: ``ep.complete()`` / ``ep.fail(reason)`` where the state says so."""

    def oracle(self, ep: "Episode") -> Subgoal | None:
        """The current stage's grounded subgoal (camera pixels) from privileged state; None when done."""
        raise NotImplementedError(f"{type(self).__name__} must define oracle()")

    def lookalikes(self, ep: "Episode") -> list[tuple[float, float]]:
        """What the current frame alone suggests for the current stage (default: the oracle's pixel)."""
        o = ep.vec.oracle_subgoal(ep.index)
        return [o.pixel_yx] if o else []

    def alternatives(self, ep: "Episode") -> list[tuple[str, str, float, float]]:
        """Other subgoals ``(verb, object, y, x)`` the current frame cannot tell from the right one (a count so
        far unknown: "once more" or "press the button now"); the memoryless planner guesses among them."""
        return []

    def after_stage(self, ep: "Episode", done: int) -> None:
        """Scripted events after stage ``done`` completes."""

    def before_control(self, ep: "Episode") -> None:
        """Before every control step (e.g. hold kinematic objects in place)."""

    def key_frame(self, ep: "Episode") -> bool:
        """Whether the frame being rendered carries a fact a later decision needs."""
        return False

    def holding(self, ep: "Episode") -> bool:
        """Whether the gripper holds something (it stays closed on the way home)."""
        return False

    def plane_z(self, verb: str) -> float | None:
        """The height a verb's target lies at, where the depth under its pixel is no target (None: none)."""
        return None


@dataclass
class Episode:
    """One episode of an :class:`AdapterVecEnv`, as its adapter sees it."""

    vec: Any  # the AdapterVecEnv
    index: int
    spec: EpisodeSpec
    env: Any  # the ManiSkill env (gym wrapper); ``u`` is its unwrapped BaseEnv
    stage: int = 0
    status: str = "running"  # running | success | failure
    reason: str = ""
    t: int = 0
    base: Any = None  # robot base position (the controller's frame)
    rotvec: Any = None  # gripper-down orientation, axis-angle
    target: Any = None  # the last commanded end-effector position
    last_obs: dict[str, Any] = field(default_factory=dict)
    state: Any = None  # the adapter's own per-episode state

    @property
    def u(self) -> Any:
        return self.env.unwrapped

    @property
    def current(self) -> Stage | None:
        st = self.spec.stages
        return st[self.stage] if self.stage < len(st) else None

    @property
    def running(self) -> bool:
        return self.status == "running"

    # ------------------------------------------------------------------ motion (robosteer's primitives)
    def tcp(self) -> np.ndarray:
        return self.u.agent.tcp.pose.p[0].numpy()

    def control(self, target: np.ndarray, grip: float) -> None:
        self.vec.control(self.index, target, grip)

    def move(self, target: tuple[float, float, float], grip: float, tol: float = 0.005, limit: int | None = None,
             speed: float | None = None) -> bool:
        return self.vec.move(self.index, target, grip, tol, limit, speed)

    def wait(self, grip: float, n: int) -> None:
        self.vec.wait(self.index, grip, n)

    def set_pose(self, actor: Any, x: float, y: float, z: float, q: list[float] | None = None) -> None:
        self.vec.set_pose(actor, x, y, z, q)

    def complete(self) -> None:
        self.vec.complete(self.index)

    def fail(self, reason: str) -> None:
        if self.running:
            self.status, self.reason = "failure", reason

    def mark_video(self) -> None:
        """Every frame so far is part of a conditioning video."""
        self.vec.mark_video(self.index)

    # ------------------------------------------------------------------ geometry of the latest frame
    def back_project(self, y: float, x: float, plane_z: float | None = None) -> np.ndarray:
        return self.vec.back_project(self.index, y, x, plane_z)

    def ray_plane(self, y: float, x: float, plane_z: float) -> np.ndarray:
        return self.vec.ray_plane(self.index, y, x, plane_z)

    def project(self, x: float, y: float, z: float) -> tuple[float, float]:
        return self.vec.project(self.index, x, y, z)

    def centroid(self, actor: Any) -> tuple[float, float] | None:
        return self.vec.centroid(self.index, actor)


__all__ = ["Episode", "TaskAdapter"]
