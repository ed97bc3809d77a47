"""MemTable environments at both levels.

* :class:`MemTableVecEnv` -- the **subgoal level**, batched: ``step({i: subgoal})`` runs the grounded actor in
  every named episode until its subgoal completes (or times out) and any scripted event has finished, and
  returns the frames each produced. Frames are rendered lazily, one every ``frame_subsample`` steps (the
  frames a planner consumes), or every step when ``record_every=1`` (videos).
* :class:`MemTableEnv` -- the **control level**, a Gymnasium env: action ``(dy, dx, grip)``, observation
  ``{"image", "state", "instruction"}``, ``info`` with progress / success / status and the oracle's subgoal.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import gymnasium as gym
import numpy as np

from robosteer.coords import CoordError, Subgoal, format_subgoal, parse_subgoal
from robosteer.envs.memtable.render import SIZE, render, render_distinct
from robosteer.envs.memtable.spec import EpisodeSpec
from robosteer.envs.registry import get_task
from robosteer.envs.memtable.world import STATUS_NAMES, SUCCESS, World

SUBGOAL_TIMEOUT = 100  # control steps one subgoal may take


@dataclass
class Frame:
    index: int  # subsampled frame index (t // frame_subsample), the unit of the keyframe buffer
    t: int  # control step at which it was rendered
    image: np.ndarray  # uint8 [256, 256, 3]
    key: bool  # shows a fact a later decision needs (reveal, swap): the oracle's keyframes
    video: bool  # part of a conditioning video shown before the episode


def _stage_info(w: World, i: int) -> dict[str, Any]:
    """Progress, status and the oracle's subgoal (plain and grounded) of episode ``i``."""
    k = int(w.stage[i])
    stages = w.specs[i].stages
    tgt = w.oracle_target(i)
    return {
        "progress": float(w.progress()[i]),
        "success": bool(w.status[i] == SUCCESS),
        "status": STATUS_NAMES[w.status[i]],
        "subgoal": stages[k].text if k < len(stages) else "",
        "grounded_subgoal": format_subgoal(*tgt) if tgt else "",
    }


class MemTableVecEnv:
    """N MemTable episodes at the subgoal level, stepped together."""

    share_frames = True  # episodes in the same drawn state share one image (False: each drawn; benchmarks)

    def __init__(
        self,
        task: str,
        difficulty: str | None = None,
        frame_subsample: int = 5,
        record_every: int | None = None,
        actor: Any | None = None,  # an actor (reset / begin / act); None: the grounded actor in-process
        spec_transform: Callable[[EpisodeSpec], EpisodeSpec] | None = None,
    ):
        if frame_subsample < 1:
            raise ValueError(f"frame_subsample must be >= 1, got {frame_subsample}")
        self.task = get_task(task)
        self.difficulty = self.task.check_difficulty(difficulty)
        self.frame_subsample = frame_subsample
        self.record_every = record_every  # None: no per-step video
        if actor is None:  # imported here: the actor reads the world this module's package defines
            from robosteer.actors.grounded import GroundedActor

            actor = GroundedActor()
        self.actor = actor
        self.spec_transform = spec_transform  # e.g. a training curriculum (spec.without_swaps)
        self.env_steps = 0
        self.frames_rendered = 0

    # -------------------------------------------------------------- episodes
    def reset(self, seeds: list[int]) -> list[list[Frame]]:
        """Start one episode per seed. Returns each episode's frames so far (the initial frame, and for video
        tasks the conditioning video)."""
        specs: list[EpisodeSpec] = [self.task.spec(s, self.difficulty) for s in seeds]
        if self.spec_transform is not None:
            specs = [self.spec_transform(sp) for sp in specs]
        self.world = World(specs)
        self.actor.reset(self.world)
        self.frames: list[list[Frame]] = [[] for _ in specs]
        self.video_frames: list[list[Frame]] = [[] for _ in specs]
        self._record(np.ones(self.world.n, bool))
        prologue = self.world.busy.copy()
        while (prologue & self.world.busy).any():  # video prologue: the robot waits, the world plays
            self._step_world(np.zeros((self.world.n, 3)), prologue & self.world.busy)
        for i in np.nonzero(prologue)[0]:
            for fr in self.frames[i] + self.video_frames[i]:
                fr.video = bool(self.world.specs[i].video)
        return [list(f) for f in self.frames]

    @property
    def n(self) -> int:
        return self.world.n

    def _record(self, stepped: np.ndarray) -> None:
        t = self.world.t
        for frames, every in ((self.frames, self.frame_subsample), (self.video_frames, self.record_every)):
            if every is None:
                continue
            due = np.nonzero(stepped & (t % every == 0))[0]
            if due.size == 0:
                continue
            imgs, which = render_distinct(self.world, due, self.share_frames)  # equal states: one image
            views = list(imgs)
            self.frames_rendered += len(due)
            key = self.world.key_frame()
            for o, i in enumerate(due):
                frames[i].append(Frame(int(t[i] // self.frame_subsample), int(t[i]), views[which[o]], bool(key[i]),
                                       False))
            if frames is self.frames:
                self.world.key_pending[due] = False  # a completed key stage marks the next kept frame only

    def _step_world(self, actions: np.ndarray, mask: np.ndarray) -> np.ndarray:
        stepped = self.world.step(actions, mask)
        self.env_steps += int(stepped.sum())
        self._record(stepped)
        return stepped

    def step(self, subgoals: dict[int, Subgoal | str | None]) -> dict[int, list[Frame]]:
        """Execute one subgoal in each named episode: a :class:`Subgoal`, actor-facing text
        (``"pick container at <y, x>"``, pixel space) or ``None`` (the instruction only).

        Returns the new frames of each. Malformed text, out-of-range coordinates or a verb the actor does not
        know execute nothing (the caller counts them).
        """
        w = self.world
        start = {i: len(self.frames[i]) for i in subgoals}
        mask = np.zeros(w.n, bool)
        for i, sg in subgoals.items():
            if isinstance(sg, str):
                try:
                    sg = parse_subgoal(sg, "pixel")
                except CoordError:
                    continue
            if not w.done[i] and self.actor.begin(w, i, sg):
                mask[i] = True
        for _ in range(SUBGOAL_TIMEOUT):
            running = mask & ~w.done & (~self.actor.done | w.busy)
            if not running.any():
                break
            self._step_world(self.actor.act(w), running)
        # a subgoal never leaves a scripted event half-played: the next decision sees its outcome
        while (mask & w.busy & ~w.done).any():
            self._step_world(np.zeros((w.n, 3)), mask & w.busy & ~w.done)
        self.actor.abort(mask)
        return {i: self.frames[i][start[i] :] for i in subgoals}

    # -------------------------------------------------------------- per-episode info
    def done(self, i: int) -> bool:
        return bool(self.world.done[i])

    def info(self, i: int) -> dict[str, Any]:
        spec = self.world.specs[i]
        k = int(self.world.stage[i])
        return {**_stage_info(self.world, i), "reason": self.world.reason[i], "stage": k,
                "n_stages": len(spec.stages), "max_decisions": spec.max_decisions, "stage_verb": spec.stages[k].verb if k < len(spec.stages) else "",
                "steps": int(self.world.t[i])}

    def oracle_subgoal(self, i: int) -> Subgoal | None:
        tgt = self.world.oracle_target(i)
        return None if tgt is None else Subgoal(tgt[0], tgt[1], tgt[2], tgt[3], "pixel")

    def lookalikes(self, i: int) -> list[tuple[float, float]]:
        return self.world.lookalikes(i)

    def instruction(self, i: int) -> str:
        return self.world.specs[i].instruction


class MemTableEnv(gym.Env):
    """Control-level MemTable task as a Gymnasium env (``gymnasium.make("robosteer/<Task>-v0")``).

    Action: float32 [3] in [-1, 1]: ``dy, dx`` (scaled by the gripper's bounded speed) and ``grip`` (> 0
    closes). While a scripted event plays (containers closing, swapping) the robot's actions are ignored.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, task: str = "ButtonUnmaskSwap", difficulty: str | None = None, obs_mode: str = "rgb",
                 render_mode: str | None = "rgb_array"):
        if obs_mode not in ("rgb", "state"):
            raise ValueError(f"obs_mode must be 'rgb' or 'state', got {obs_mode!r}")
        self.task = get_task(task)
        self.difficulty = self.task.check_difficulty(difficulty)
        self.obs_mode, self.render_mode = obs_mode, render_mode
        self.action_space = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
        spaces = {
            # gripper y, x (px), gripper closed, holding, stage index, control step
            "state": gym.spaces.Box(np.zeros(6, np.float32), np.array([255, 255, 1, 1, 64, 1e6], np.float32)),
            "instruction": gym.spaces.Text(max_length=400, charset=frozenset(gym.spaces.text.alphanumeric) | frozenset(" ,.-'")),
        }
        if obs_mode == "rgb":
            spaces["image"] = gym.spaces.Box(0, 255, (SIZE, SIZE, 3), np.uint8)
        self.observation_space = gym.spaces.Dict(spaces)
        self.world: World | None = None

    def _obs(self) -> dict[str, Any]:
        w = self.world
        state = np.array(
            [w.gpos[0, 0], w.gpos[0, 1], float(w.gclosed[0]), float(w.held[0] >= 0), w.stage[0], w.t[0]],
            np.float32,
        )
        obs: dict[str, Any] = {"state": state, "instruction": w.specs[0].instruction}
        if self.obs_mode == "rgb":
            obs["image"] = render(w)[0]
        return obs

    def _info(self) -> dict[str, Any]:
        return _stage_info(self.world, 0)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is None:
            seed = int(self.np_random.integers(0, 2**31))
        self.world = World([self.task.spec(seed, self.difficulty)])
        return self._obs(), self._info()

    def step(self, action):
        if self.world is None:
            raise RuntimeError("call reset() before step()")
        before = float(self.world.progress()[0])
        self.world.step(np.asarray(action, float).reshape(1, 3))
        info = self._info()
        reward = info["progress"] - before  # dense: completed stage fraction
        terminated = info["status"] in ("success", "fail")
        truncated = info["status"] == "timeout"
        return self._obs(), reward, terminated, truncated, info

    def render(self):
        return render(self.world)[0] if self.world is not None else None
