"""MemTable-Goal: ten language-conditioned control-level tasks in one scene, for a reactive token-action policy.

Built the way LIBERO-Goal is: every task shares one scene (three cubes, a bin, a pad and a button at seeded
positions) and only the instruction says what to do, so the policy must read the language. No task needs
memory: everything a decision needs is in the current frame (a pressed button changes colour, a held cube is
drawn lifted).

* **Initial states.** A state is an integer. States ``0..49`` are each task's 50 fixed evaluation states;
  states from :data:`TRAIN_STATES_START` on are training states. Their layouts come from disjoint seed ranges
  (the ``test`` and ``train`` splits of :data:`robosteer.envs.registry.SPLITS`), so a trainer that draws
  training states can never see an evaluation layout.
* **Actions.** ``[N, 3]``: ``dy, dx`` in [-1, 1] (times the gripper speed) and ``grip`` (> 0 closes), the
  MemTable world's control level; :class:`GoalEnv` steps ``N`` episodes as arrays in one call.
* **Frames.** Rendered only when :meth:`GoalEnv.observe` is called, for the episodes asked for, and reduced
  to ``size`` x ``size`` (default 128: every second pixel of the 256 x 256 camera).
* **Expert.** :class:`GoalExpert` drives the grounded actor with the world's oracle subgoals: a scripted
  control-level expert for demonstrations (about 90% success: grasps that land off-centre slip).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from robosteer.envs.memtable.render import SIZE, render
from robosteer.envs.memtable.spec import BIN, BUTTON, CUBE, PAD, EpisodeSpec, ObjectSpec, Stage
from robosteer.envs.memtable.tasks.base import spaced_points
from robosteer.envs.memtable.world import SUCCESS, World, episode_rng
from robosteer.envs.registry import SPLITS
from robosteer.errors import RobosteerError

N_EVAL_STATES = 50
TRAIN_STATES_START = 1000  # training states are 1000, 1001, ... (any integer from here on)
MAX_TRAIN_STATE = TRAIN_STATES_START + (SPLITS["train"][1] - SPLITS["train"][0]) // 16 - 1
CUBE_HALF, BIN_HALF, PAD_HALF, BUTTON_HALF = 10.0, 20.0, 18.0, 12.0
CUBES = ("red", "green", "blue")
# object slots of the shared scene
RED, GREEN, BLUE, SLOT_BIN, SLOT_PAD, SLOT_BUTTON = range(6)


@dataclass(frozen=True)
class GoalTask:
    name: str
    instruction: str
    stages: tuple[tuple[str, int], ...]  # (verb, object slot)
    max_steps: int


def _put(cube: int, zone: int) -> tuple[tuple[str, int], ...]:
    return (("pick", cube), ("place", zone))


GOAL_TASKS: tuple[GoalTask, ...] = (
    GoalTask("press_then_bin_red", "press the button and put the red cube in the bin",
             (("press", SLOT_BUTTON),) + _put(RED, SLOT_BIN), 150),
    GoalTask("red_in_bin", "put the red cube in the bin", _put(RED, SLOT_BIN), 100),
    GoalTask("green_in_bin", "put the green cube in the bin", _put(GREEN, SLOT_BIN), 100),
    GoalTask("blue_on_pad", "put the blue cube on the pad", _put(BLUE, SLOT_PAD), 100),
    GoalTask("red_on_pad", "put the red cube on the pad", _put(RED, SLOT_PAD), 100),
    GoalTask("green_on_button", "put the green cube on the button", _put(GREEN, SLOT_BUTTON), 100),
    GoalTask("press_button", "press the button", (("press", SLOT_BUTTON),), 60),
    GoalTask("blue_in_bin", "put the blue cube in the bin", _put(BLUE, SLOT_BIN), 100),
    GoalTask("green_on_pad", "put the green cube on the pad", _put(GREEN, SLOT_PAD), 100),
    GoalTask("blue_on_button", "put the blue cube on the button", _put(BLUE, SLOT_BUTTON), 100),
)
TASK_NAMES = tuple(t.name for t in GOAL_TASKS)


def task_id(task: "int | str") -> int:
    """A goal task by index (0..9) or name; one clear error otherwise."""
    if isinstance(task, str) and task.isdigit():
        task = int(task)
    if isinstance(task, int) or isinstance(task, np.integer):
        if not 0 <= int(task) < len(GOAL_TASKS):
            raise RobosteerError(f"unknown goal task {task}: tasks are 0..{len(GOAL_TASKS) - 1}")
        return int(task)
    if task not in TASK_NAMES:
        from robosteer.registry import did_you_mean

        raise RobosteerError(f"unknown goal task {task!r}{did_you_mean(str(task), list(TASK_NAMES))} "
                             f"(or an index 0..{len(GOAL_TASKS) - 1})")
    return TASK_NAMES.index(task)


def parse_tasks(text: str) -> list[int]:
    """``all`` (or empty) -> every task; else ids / names, comma-separated."""
    if text.strip().lower() in ("all", ""):
        return list(range(len(GOAL_TASKS)))
    return [task_id(t.strip()) for t in text.split(",") if t.strip()]


def check_state(state: int) -> int:
    state = int(state)
    if 0 <= state < N_EVAL_STATES or TRAIN_STATES_START <= state <= MAX_TRAIN_STATE:
        return state
    raise RobosteerError(f"unknown initial state {state}: evaluation states are 0..{N_EVAL_STATES - 1}, training "
                         f"states {TRAIN_STATES_START}..{MAX_TRAIN_STATE}")


def is_eval_state(state: int) -> bool:
    return 0 <= int(state) < N_EVAL_STATES


def state_seed(task: int, state: int) -> int:
    """The layout seed of (task, state): evaluation states in the ``test`` split, training states in ``train``."""
    state = check_state(state)
    if is_eval_state(state):
        return SPLITS["test"][0] + 1000 * task + state
    return SPLITS["train"][0] + 16 * (state - TRAIN_STATES_START) + task


def goal_spec(task: "int | str", state: int) -> EpisodeSpec:
    """The episode of ``task`` from initial ``state``."""
    t = task_id(task)
    return _layout_spec(state_seed(t, state), [t])


def _layout_spec(seed: int, tasks: list[int]) -> EpisodeSpec:
    """The shared scene laid out from ``seed``, with the stages of ``tasks`` one after another (one task, or a
    chain; the instruction is the first task's, the step budget their sum)."""
    rng = episode_rng(seed, "layout")
    pts = spaced_points(rng, 7, (28.0, 228.0), (28.0, 228.0), 52.0)
    halves = (CUBE_HALF, CUBE_HALF, CUBE_HALF, BIN_HALF, PAD_HALF, BUTTON_HALF)
    kinds = (CUBE, CUBE, CUBE, BIN, PAD, BUTTON)
    colors = CUBES + ("", "", "")
    objects = tuple(ObjectSpec(k, y, x, h, color=c) for k, (y, x), h, c in zip(kinds, pts[:6], halves, colors))
    names = ("red cube", "green cube", "blue cube", "bin", "pad", "button")
    stages = tuple(Stage(verb, slot, f"{verb} the {names[slot]}") for t in tasks for verb, slot in GOAL_TASKS[t].stages)
    first = GOAL_TASKS[tasks[0]]
    name = first.name if len(tasks) == 1 else "chain:" + ",".join(GOAL_TASKS[t].name for t in tasks)
    return EpisodeSpec(task=name, seed=seed, difficulty="goal", instruction=first.instruction, objects=objects,
                       stages=stages, gripper=pts[6], max_steps=sum(GOAL_TASKS[t].max_steps for t in tasks))


CHAIN_LEN = 5  # tasks per chain, as CALVIN's evaluation chains
N_CHAINS = 1000  # evaluation chains (CALVIN evaluates 1,000 sequences)
# what each task does, for composing chains: (cube moved or -1, destination slot or -1, presses the button)
_EFFECT = {t.name: (next((sl for v, sl in t.stages if v == "pick"), -1),
                    next((sl for v, sl in t.stages if v == "place"), -1),
                    any(v == "press" for v, _ in t.stages)) for t in GOAL_TASKS}


@dataclass(frozen=True)
class Chain:
    """A chain of goal tasks done one after another in one scene (CALVIN's long-horizon evaluation, on
    MemTable-Goal): ``tasks`` in order, ``stage_end[k]`` the world stage index after task ``k``."""

    index: int
    tasks: tuple[int, ...]
    stage_end: tuple[int, ...]
    spec: EpisodeSpec


def chain(index: int, length: int = CHAIN_LEN) -> Chain:
    """Evaluation chain ``index`` (0..N_CHAINS - 1): a layout from the test split beyond every task's
    evaluation states, and ``length`` tasks drawn so each stays possible after the ones before it (a cube in
    the bin is gone; the button is pressed once; the pad and the button hold one cube each)."""
    if not 0 <= int(index) < N_CHAINS:
        raise RobosteerError(f"unknown chain {index}: chains are 0..{N_CHAINS - 1}")
    seed = SPLITS["test"][0] + 900_000 + int(index)
    rng = episode_rng(seed, "chain")
    gone, pressed, taken = set(), False, {}  # taken: destination slot -> cube on it
    tasks: list[int] = []
    for _ in range(length):
        ok = []
        for t, gt in enumerate(GOAL_TASKS):
            cube, dest, press = _EFFECT[gt.name]
            if press and pressed or cube in gone or (dest in taken and taken[dest] != cube):
                continue
            if cube >= 0 and taken.get(dest) == cube:
                continue  # already there
            ok.append(t)
        if not ok:
            break
        t = ok[int(rng.integers(len(ok)))]
        cube, dest, press = _EFFECT[GOAL_TASKS[t].name]
        pressed |= press
        if cube >= 0:
            taken = {d: c for d, c in taken.items() if c != cube}
            if dest == SLOT_BIN:
                gone.add(cube)
            else:
                taken[dest] = cube
        tasks.append(t)
    ends = np.cumsum([len(GOAL_TASKS[t].stages) for t in tasks])
    return Chain(int(index), tuple(tasks), tuple(int(e) for e in ends), _layout_spec(seed, tasks))


class GoalEnv:
    """``N`` MemTable-Goal episodes stepped as arrays: ``step(actions[N, 3])``; frames only on ``observe``."""

    def __init__(self, tasks: "list[int] | np.ndarray", states: "list[int] | np.ndarray", size: int = 128,
                 noise_seeds: "list[int] | None" = None, resample: str = "stride",
                 chains: "list[Chain] | None" = None):
        """``noise_seeds``: one per episode, seeding the world's chance events (grasp slips) so trials from one
        initial state differ; by default the layout seed does. ``resample``: how frames shrink to ``size``:
        ``stride`` keeps every k-th pixel (what the cloned VLAs were trained on), ``area`` averages k x k blocks
        (small frames that keep thin parts such as the gripper's fingers). ``chains``: run these chains instead
        (``tasks`` then holds each chain's first task and ``states`` its index)."""
        if resample not in ("stride", "area"):
            raise RobosteerError(f"unknown resample {resample!r} (stride or area)")
        self.resample = resample
        if chains is not None:
            tasks, states = [c.tasks[0] for c in chains], [c.index for c in chains]
        else:
            tasks, states = [task_id(int(t)) for t in tasks], [check_state(s) for s in states]
        if len(tasks) != len(states) or not tasks:
            raise RobosteerError(f"GoalEnv needs one task per state, got {len(tasks)} tasks and {len(states)} states")
        if SIZE % size:
            raise RobosteerError(f"frame size {size} must divide the camera's {SIZE}")
        self.tasks, self.states, self.size = np.asarray(tasks), np.asarray(states), int(size)
        self.instructions = [GOAL_TASKS[t].instruction for t in tasks]
        self.world = World([c.spec for c in chains] if chains is not None else
                           [goal_spec(t, s) for t, s in zip(tasks, states)])
        if noise_seeds is not None:
            if len(noise_seeds) != len(tasks):
                raise RobosteerError(f"GoalEnv needs one noise seed per episode, got {len(noise_seeds)}")
            self.world.env_rng = [episode_rng(int(s), "env") for s in noise_seeds]

    @property
    def n(self) -> int:
        return self.world.n

    @property
    def done(self) -> np.ndarray:
        return self.world.done.copy()

    @property
    def success(self) -> np.ndarray:
        return self.world.status == SUCCESS

    @property
    def t(self) -> np.ndarray:
        return self.world.t.copy()

    def observe(self, idx: "np.ndarray | list[int] | None" = None) -> np.ndarray:
        """uint8 ``[len(idx), size, size, 3]`` frames of episodes ``idx`` (default: those still running)."""
        idx = np.nonzero(~self.world.done)[0] if idx is None else np.asarray(idx, np.int64)
        frames = render(self.world, idx)
        k = SIZE // self.size
        if k == 1:
            return frames
        if self.resample == "area":
            n = len(frames)
            blocks = frames.reshape(n, self.size, k, self.size, k, 3).astype(np.float32).mean((2, 4))
            return np.rint(blocks).astype(np.uint8)
        return frames[:, ::k, ::k]

    def scene(self, idx: "np.ndarray | list[int]") -> np.ndarray:
        """float32 ``[len(idx), 7, 2]``: the (y, x) image positions of the three cubes, bin, pad, button and
        the gripper, scaled to [-1, 1] over the frame (a supervision target for keypoint image encoders)."""
        idx = np.asarray(idx, np.int64)
        pts = np.concatenate([self.world.pos[idx], self.world.gpos[idx][:, None]], 1)
        return (pts / (SIZE - 1) * 2.0 - 1.0).astype(np.float32)

    def step(self, actions: np.ndarray, active: "np.ndarray | None" = None) -> np.ndarray:
        """Advance the running episodes (or those in ``active``) by one control step; returns the [N] mask
        of episodes that stepped. ``actions``: float [N, 3]."""
        a = np.asarray(actions, float)
        if a.shape != (self.n, 3):
            raise RobosteerError(f"GoalEnv.step takes actions [N={self.n}, 3], got {tuple(a.shape)}")
        return self.world.step(a, active)

    def close(self) -> None:
        """Nothing to release (the batched-env interface MetaWorld's batch shares: its envs go back to a pool)."""

    def info(self, i: int) -> dict:
        w = self.world
        return {"task": GOAL_TASKS[int(self.tasks[i])].name, "state": int(self.states[i]), "steps": int(w.t[i]),
                "success": bool(w.status[i] == SUCCESS), "reason": w.reason[i], "progress": float(w.progress()[i])}


class GoalExpert:
    """The scripted control-level expert: the grounded actor executing the world's oracle subgoal, re-issued
    whenever the actor goes idle."""

    def __init__(self, env: GoalEnv, jitter_px: float = 2.0):
        from robosteer.actors.grounded import GroundedActor
        from robosteer.coords import Subgoal

        self._subgoal = Subgoal
        self.env = env
        self.actor = GroundedActor(jitter_px=jitter_px)
        self.actor.reset(env.world)

    def act(self) -> np.ndarray:
        """Actions [N, 3] for the current state (the actor's motion programs advance)."""
        w = self.env.world
        for i in np.nonzero(self.actor.done & ~w.done)[0]:
            tgt = w.oracle_target(int(i))
            if tgt is not None:
                self.actor.begin(w, int(i), self._subgoal(tgt[0], tgt[1], tgt[2], tgt[3], "pixel"))
        return self.actor.act(w)


__all__ = ["CHAIN_LEN", "Chain", "N_CHAINS", "chain", "GOAL_TASKS", "GoalEnv", "GoalExpert", "GoalTask", "MAX_TRAIN_STATE", "N_EVAL_STATES", "parse_tasks",
           "TASK_NAMES", "TRAIN_STATES_START", "check_state", "goal_spec", "is_eval_state", "state_seed", "task_id"]
