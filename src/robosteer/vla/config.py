"""Configs of the frozen-VLA lever's trainers (no torch import: the CLI reads them to build its options)."""

from __future__ import annotations

from dataclasses import dataclass

from robosteer.errors import RobosteerError


@dataclass
class BCConfig:
    demos_per_task: int = 100  # expert episodes per task (training states; failures dropped)
    steps: int = 3000  # optimizer steps
    batch: int = 64
    lr: float = 3e-3
    weight_decay: float = 0.0
    seed: int = 0
    hidden: int = 64  # Llama width
    layers: int = 2  # Llama decoder layers
    heads: int = 4
    image_size: int = 64  # the model's input (frames are area-averaged to it)
    patch_size: int = 16
    keypoints: int = 16  # spatial-softmax keypoint tokens (0: one token per image patch instead)
    init_range: float = 0.125  # std of the initial language-model weights (about 1 / sqrt(hidden))
    keypoint_weight: float = 20.0  # keypoints only: the first ones regress the scene's points (memtable: the
    # cubes', bin's, pad's, button's and gripper's; metaworld: object, goal, gripper), as a pretrained vision
    # backbone knows where things are (0: off)
    egocentric: bool = True  # supervised keypoints: tokens also carry their offset from the gripper's keypoint
    shift_px: int = 3  # random-shift augmentation of each training image by up to this many pixels (0: none)
    tasks: str = ""  # goal tasks cloned and evaluated (ids / names, comma-separated; "" = every task; metaworld:
    # the suite's tasks, MetaWorld names, "" = button-press-v3, drawer-close-v3, plate-slide-v3)
    suite: str = "memtable"  # memtable | metaworld (robosteer.envs.suites)
    camera: str = "corner"  # metaworld: the camera the policy sees through
    max_steps: int = 150  # metaworld: an episode's step budget
    eval_trials: int = 1  # trials per evaluation state in the closing evaluation (0: none)
    threads: int = 0

    def __post_init__(self) -> None:
        for k in ("demos_per_task", "steps", "batch", "hidden", "layers", "heads", "image_size", "patch_size"):
            if getattr(self, k) < 1:
                raise RobosteerError(f"bc {k} must be >= 1, got {getattr(self, k)}")
        if self.image_size % self.patch_size or self.hidden % self.heads:
            raise RobosteerError("bc image_size must be a multiple of patch_size and hidden of heads")
        if self.lr <= 0:
            raise RobosteerError(f"bc lr must be > 0, got {self.lr}")
        if self.keypoints < 0 or self.init_range <= 0 or self.shift_px < 0 or self.keypoint_weight < 0:
            raise RobosteerError("bc keypoints, shift_px and keypoint_weight must be >= 0 and init_range > 0")
        points = self.make_suite().scene_points
        if self.keypoints and self.keypoint_weight and self.keypoints < points:
            raise RobosteerError(f"bc keypoint_weight supervises {points} keypoints; give --keypoints >= "
                                 f"{points} or --keypoint-weight 0")

    def make_suite(self):  # -> robosteer.envs.suites.Suite
        from robosteer.envs.suites import get_suite

        if self.suite == "memtable":
            return get_suite("memtable")
        names = tuple(t.strip() for t in self.tasks.split(",") if t.strip() and t.strip().lower() != "all")
        return get_suite(self.suite, tasks=names, camera=self.camera, image_size=self.image_size,
                         max_steps=self.max_steps)


GROUP_BY = ("batch", "state")


@dataclass
class VLATrainConfig:
    """GRPO on a steering module of a frozen VLA ("Lightweight Adaptation of Pretrained Robot Manipulation
    Systems", section 4.2.2, eqs. 6-7); defaults are the paper's where it gives them."""

    policy: str = ""  # policy folder (`vla bc`)
    trust_remote_code: bool = False  # run the policy folder's own modeling code (a real OpenVLA-style checkpoint)
    unnorm_key: str = ""  # an OpenVLA-style folder's dataset whose action statistics un-normalise ("": its only one)
    module: str = "soft_prompt"  # soft_prompt | prefix
    k: int = 16  # soft-prompt vectors / prefix slots
    mode: str = "add"  # soft prompt: add (eq. 5) | prepend
    tasks: str = ""  # goal tasks trained on (ids / names, comma-separated; "" = every task)
    group_by: str = "batch"  # batch: one group of all rollouts (the seed) | state: normalised per initial state
    rollouts: int = 8  # episodes kept per step (n_rollouts)
    per_state: int = 4  # group_by=state: rollouts per initial state
    steps: int = 50
    lr: float = 1e-2
    weight_decay: float = 0.0
    temperature: float = 1.3
    scale_std: bool = True  # eq. 6 divides by the group's std
    dynamic_sampling: bool = True  # drop groups whose rewards are all equal ...
    max_draws: int = 3  # ... drawing at most this many times the kept rollouts per step
    eps_low: float = 0.2
    eps_high: float = 0.28
    epochs: int = 1  # passes over a step's rollouts (1: on-policy, the ratio is 1)
    minibatch: int = 512  # policy steps per backward pass
    kl_weight: float = 0.0  # k3 KL to the policy without the module
    grad_clip: float = 1.0
    curriculum: str = ""  # a `vla states --split train` states.json: train on its states ...
    curriculum_min: float = 0.6  # ... whose success is at least this
    bc_steps: int = 0  # BC warm start: supervised steps on the module before GRPO (0: none)
    bc_demos: int = 16  # expert demonstrations per task for the warm start
    bc_lr: float = 1e-2
    eval_every: int = 0  # 0: no evaluation during training
    eval_states: int = 10  # evaluation states 0..N-1 used by those evaluations
    save_every: int = 10
    seed: int = 0
    threads: int = 0
    device: str = "cpu"
    act_loop: str = "auto"  # auto | graph | cache: how act decodes (graph: CUDA graphs of the prefill and decode steps)

    def check(self) -> "VLATrainConfig":
        from robosteer.registry import did_you_mean

        if self.module not in ("soft_prompt", "prefix"):
            raise RobosteerError(f"unknown steering module {self.module!r}"
                                 f"{did_you_mean(self.module, ['soft_prompt', 'prefix'])}")
        if self.group_by not in GROUP_BY:
            raise RobosteerError(f"unknown --group-by {self.group_by!r}; choose batch or state")
        if self.act_loop not in ("auto", "graph", "cache"):
            raise RobosteerError(f"unknown --act-loop {self.act_loop!r}; choose auto, graph or cache")
        for k in ("k", "rollouts", "steps", "max_draws", "epochs", "minibatch", "eval_states"):
            if getattr(self, k) < 1:
                raise RobosteerError(f"vla train {k} must be >= 1, got {getattr(self, k)}")
        if self.group_by == "state" and (self.per_state < 2 or self.rollouts % self.per_state):
            raise RobosteerError(f"--group-by state needs per_state >= 2 dividing rollouts, got per_state "
                                 f"{self.per_state} for {self.rollouts} rollouts")
        if self.lr <= 0 or self.temperature <= 0:
            raise RobosteerError("vla train lr and temperature must be > 0")
        if not 0 <= self.curriculum_min <= 1:
            raise RobosteerError(f"curriculum_min must be in [0, 1], got {self.curriculum_min}")
        return self


__all__ = ["BCConfig", "GROUP_BY", "VLATrainConfig"]
