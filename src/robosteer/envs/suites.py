"""Goal suites: the task sets a token-action policy or a video planner is trained, steered and evaluated on.

A suite names its tasks and their instructions, splits initial states into evaluation states (``0..49``) and a
disjoint range of training states, builds the batched env of a list of (task, state) episodes and its scripted
expert, and says how many scene points its env reports for keypoint supervision (the gripper's last).

* ``memtable``: MemTable-Goal, the embedded default (:mod:`robosteer.envs.memtable.goal`): 10 tasks in one
  scene, training states from 1000 on.
* ``metaworld``: MetaWorld v3 tasks seen from one camera (:class:`robosteer.envs.metaworld.MetaWorldBatch`).
  A state is an MT1 seed: states 0..49 are the 50 goal variations MT1 draws with seed 0, training states 50..949
  further variations (18 more blocks of 50, never an evaluation layout), 950..999 held out for the cloning
  loss. Scene points: the task's object, its goal and the gripper, projected into the camera.
* ``libero_goal`` (and LIBERO's other suites by their names): LIBERO through
  :class:`robosteer.envs.libero.LiberoBatch` with OpenVLA's evaluation conventions (the agentview frame rotated
  180 degrees at 256 px, which a checkpoint's own processor resizes to its 224; 10 settle steps; the gripper
  inverted; goal's 300-step budget). States are LIBERO's 50 fixed initial states of each task, all of them
  evaluation states: LIBERO has no others, so the suite evaluates (``vla eval``, ``vla states``) and has no
  training states and no scripted expert.

A policy folder records its suite (``suite.json``, written by ``robosteer vla bc``), so the trainer, the
evaluator and the diagnostic rebuild the same suite from the folder alone.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from robosteer.errors import RobosteerError

SUITE_FILE = "suite.json"
LIBERO_SUITES = ("libero_goal", "libero_spatial", "libero_object", "libero_10", "libero_90")
SUITES = ("memtable", "metaworld") + LIBERO_SUITES
METAWORLD_TASKS = ("button-press-v3", "drawer-close-v3", "plate-slide-v3")


@dataclass
class Suite:
    """One goal suite (build it with :func:`get_suite`)."""

    name: str = "memtable"
    tasks: tuple[str, ...] = ()  # metaworld: the tasks of this suite (its task ids index this)
    camera: str = "corner"  # metaworld
    image_size: int = 0  # rendered frame size (0: the suite's: metaworld 64, LIBERO 256 as OpenVLA's evaluation)
    max_steps: int = 0  # step budget of an episode (0: the suite's: metaworld 150, LIBERO's per suite, goal 300)
    invert_gripper: bool = True  # LIBERO: the policy's +1 opens the gripper (OpenVLA's data), LIBERO's closes it
    task_names: tuple[str, ...] = field(init=False, default=())
    instructions: tuple[str, ...] = field(init=False, default=())

    def __post_init__(self) -> None:
        if self.name not in SUITES:
            from robosteer.registry import did_you_mean

            raise RobosteerError(f"unknown suite {self.name!r}{did_you_mean(self.name, list(SUITES))}")
        if self.name == "memtable":
            from robosteer.envs.memtable.goal import GOAL_TASKS

            self.task_names = tuple(t.name for t in GOAL_TASKS)
            self.instructions = tuple(t.instruction for t in GOAL_TASKS)
            self.tasks = ()
            self.image_size, self.max_steps = self.image_size or 64, self.max_steps or 150
            return
        if self.libero:
            from robosteer.envs.libero import MAX_STEPS, task_table

            names, instructions = task_table(self.name)
            self.tasks = self.task_names = tuple(names)
            self.instructions = tuple(instructions)
            self.image_size, self.max_steps = self.image_size or 256, self.max_steps or MAX_STEPS[self.name]
            if self.image_size < 16 or self.max_steps < 1:
                raise RobosteerError("LIBERO image_size must be >= 16 and max_steps >= 1")
            return
        from robosteer.envs.metaworld import CAMERAS, check_name, instruction

        self.image_size, self.max_steps = self.image_size or 64, self.max_steps or 150
        self.tasks = tuple(self.tasks) or METAWORLD_TASKS
        for t in self.tasks:
            check_name(t)  # the names alone where MetaWorld is not installed: building an env then says so
        if self.camera not in CAMERAS:
            raise RobosteerError(f"unknown MetaWorld camera {self.camera!r}; choose one of {', '.join(CAMERAS)}")
        if self.image_size < 16 or self.max_steps < 1:
            raise RobosteerError("metaworld image_size must be >= 16 and max_steps >= 1")
        self.task_names = self.tasks
        self.instructions = tuple(instruction(t) for t in self.tasks)

    @property
    def libero(self) -> bool:
        return self.name in LIBERO_SUITES

    # ----------------------------------------------------------------------------------------- states
    @property
    def n_eval_states(self) -> int:
        return 50

    @property
    def train_start(self) -> int:
        if self.name == "memtable":
            from robosteer.envs.memtable.goal import TRAIN_STATES_START

            return TRAIN_STATES_START
        return 50

    @property
    def max_train_state(self) -> int:
        """The last state GRPO draws from. On MetaWorld the cloning loss's held-out states (:attr:`val_start` on)
        lie beyond it; on MemTable-Goal they lie inside GRPO's range (501,000-501,049 of 1,000-625,999): no
        demonstration comes from them, but GRPO may draw them, as it may any training state."""
        if self.name == "memtable":
            from robosteer.envs.memtable.goal import MAX_TRAIN_STATE

            return MAX_TRAIN_STATE
        return 949

    @property
    def val_start(self) -> int:
        """Training-range states no demonstration is drawn from: the cloning loss's held-out demonstrations
        (held out from behaviour cloning only; see :attr:`max_train_state`)."""
        return self.train_start + 500_000 if self.name == "memtable" else 950

    @property
    def action_dim(self) -> int:
        return 3 if self.name == "memtable" else 7 if self.libero else 4

    @property
    def scene_points(self) -> int:
        """Points ``env.scene(idx)`` reports per episode (the gripper's is the last)."""
        return 7 if self.name == "memtable" else 0 if self.libero else 3

    @property
    def batch(self) -> int:
        """Episodes stepped together in evaluation (MetaWorld holds one MuJoCo env and renderer each, ~115 MB,
        and steps them one after another, so a larger batch would only save policy calls)."""
        return 256 if self.name == "memtable" else 8 if self.libero else 16

    def task_id(self, task: "int | str") -> int:
        if self.name == "memtable":
            from robosteer.envs.memtable.goal import task_id

            return task_id(task)
        if isinstance(task, str) and task.isdigit():
            task = int(task)
        if isinstance(task, int):
            if not 0 <= task < len(self.tasks):
                raise RobosteerError(f"unknown task {task}: this suite's tasks are 0..{len(self.tasks) - 1}")
            return task
        if task not in self.tasks:
            from robosteer.registry import did_you_mean

            raise RobosteerError(f"task {task!r} is not in this suite{did_you_mean(str(task), list(self.tasks))} "
                                 f"(or an index 0..{len(self.tasks) - 1})")
        return self.tasks.index(task)

    def parse_tasks(self, text: str) -> list[int]:
        """``all`` (or empty) -> every task; else ids / names, comma-separated."""
        if text.strip().lower() in ("all", ""):
            return list(range(len(self.task_names)))
        return [self.task_id(t.strip()) for t in text.split(",") if t.strip()]

    def check_state(self, state: int) -> int:
        state = int(state)
        if self.name == "memtable":
            from robosteer.envs.memtable.goal import check_state

            return check_state(state)
        if self.libero:
            if 0 <= state < self.n_eval_states:
                return state
            raise RobosteerError(f"unknown initial state {state}: {self.name} has LIBERO's 50 fixed initial states "
                                 "per task (0..49), all evaluation states, and no training states")
        if 0 <= state <= self.val_start + 49:
            return state
        raise RobosteerError(f"unknown initial state {state}: evaluation states are 0..49, training states "
                             f"{self.train_start}..{self.max_train_state}")

    def is_eval_state(self, state: int) -> bool:
        return 0 <= int(state) < self.n_eval_states

    def state_seed(self, task: int, state: int) -> int:
        """A seed unique to (task, state): episode and sampler seeds derive from it."""
        if self.name == "memtable":
            from robosteer.envs.memtable.goal import state_seed

            return state_seed(task, state)
        return 10_000 * (int(task) + 1) + self.check_state(state)

    # ------------------------------------------------------------------------------------------- envs
    def make_env(self, tasks: list[int], states: list[int], noise_seeds: "list[int] | None" = None,
                 frame_size: "int | None" = None, camera: "str | None" = None, lazy_frames: bool = False) -> Any:
        """The batched env of episodes ``(tasks[i], states[i])``; ``noise_seeds`` seed chance events where the
        simulator has them (MuJoCo steps deterministically: MetaWorld ignores them). ``frame_size`` and
        ``camera`` override the suite's frames (MemTable: area-averaged from its 256 px camera; by default
        every second pixel, 128 px). ``lazy_frames``: MetaWorld renders a frame only when ``observe`` asks
        (MemTable's frames are cheap either way)."""
        if self.name == "memtable":
            from robosteer.envs.memtable.goal import GoalEnv

            if frame_size is None:
                return GoalEnv(tasks, states, noise_seeds=noise_seeds)
            return GoalEnv(tasks, states, size=frame_size, noise_seeds=noise_seeds, resample="area")
        if self.libero:
            from robosteer.envs.libero import LiberoBatch

            return LiberoBatch(self.name, [self.task_id(int(t)) for t in tasks], [self.check_state(s) for s in states],
                               frame_size or self.image_size, self.max_steps, self.invert_gripper)
        from robosteer.envs.metaworld import CAMERAS, MetaWorldBatch

        camera = camera or self.camera
        if camera not in CAMERAS:
            raise RobosteerError(f"unknown MetaWorld camera {camera!r}; choose one of {', '.join(CAMERAS)}")
        return MetaWorldBatch([self.tasks[self.task_id(int(t))] for t in tasks],
                              [self.check_state(s) for s in states], camera, frame_size or self.image_size,
                              self.max_steps, lazy_frames=lazy_frames)

    def expert(self, env: Any) -> Any:
        if self.name == "memtable":
            from robosteer.envs.memtable.goal import GoalExpert

            return GoalExpert(env)
        if self.libero:
            raise RobosteerError(f"{self.name} has no scripted expert: LIBERO's demonstrations are datasets, not "
                                 "a policy robosteer can run")
        from robosteer.envs.metaworld import MetaWorldBatchExpert

        return MetaWorldBatchExpert(env)

    def release(self) -> None:
        """Free the simulators kept for reuse between batches (MetaWorld keeps idle envs and their renderers;
        call this when a kind of episode will not come again)."""
        if self.name == "metaworld":
            from robosteer.envs.metaworld import release_pool

            release_pool()
        elif self.libero:
            from robosteer.envs.libero import release_pool as release_libero

            release_libero()

    # ----------------------------------------------------------------------------------------- storage
    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        for k in ("task_names", "instructions"):
            d.pop(k)
        d["tasks"] = [] if self.libero else list(d["tasks"])  # LIBERO's come from its benchmark table
        return d

    def save(self, folder: str | Path) -> Path:
        path = Path(folder) / SUITE_FILE
        path.write_text(json.dumps(self.to_dict(), indent=1) + "\n")
        return path


def get_suite(name: str = "memtable", **kw: Any) -> Suite:
    return Suite(name, **kw)


def suite_of(policy_dir: "str | Path | None") -> Suite:
    """The suite a policy folder was cloned on (``suite.json``; a folder without one is MemTable-Goal's)."""
    if policy_dir is None:
        return Suite()
    path = Path(policy_dir) / SUITE_FILE
    if not path.is_file():
        return Suite()
    try:
        d = json.loads(path.read_text())
        return Suite(d.pop("name"), tasks=tuple(d.pop("tasks", ())), **d)
    except RobosteerError:
        raise
    except (ValueError, KeyError, TypeError) as e:
        raise RobosteerError(f"{path} is not a suite file ({e}); rewrite it or clone the policy again") from None


MEMTABLE = Suite()

__all__ = ["LIBERO_SUITES", "MEMTABLE", "METAWORLD_TASKS", "SUITES", "SUITE_FILE", "Suite", "get_suite", "suite_of"]
