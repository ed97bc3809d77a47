"""Settings of the RL trainer (``robosteer train``) and its named presets."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from robosteer.envs.registry import get_task, resolve_tasks
from robosteer.errors import RobosteerError
from robosteer.memory.window import MemoryMode

ALGOS = ("grpo", "rloo", "ppo")
CREDITS = ("episode", "stage")
FREEZE = ("none", "encoder", "memory")  # TinyPlanner.FREEZE_PARTS (checked here before any folder is made)
REWARDS = ("progress", "binary")


@dataclass
class RLConfig:
    algo: str = "grpo"  # grpo | rloo | ppo
    init: str = ""  # warm-start checkpoint folder (runs/SFT/last); also the KL reference
    hf: dict[str, Any] = field(default_factory=dict)  # no init: start the hf planner (HFConfig fields, model=PATH)
    task: str = "ButtonUnmaskSwap"  # a task, or a suite (suite:all, suite:permanence, A,B): a task per group
    difficulty: str | None = None  # easy | medium | hard (None: each task's default)
    memory: str = "standard"  # standard | reset | no_fifo (buffer ablations trained the same way)
    steps: int = 30  # optimizer steps in all (a resumed run counts the ones done)
    group_size: int = 8  # K episodes per seed
    groups_per_step: int = 4  # B groups kept per optimizer step
    max_groups_drawn: int = 0  # DAPO budget: groups sampled per step, dropped ones included (0: 3 x
    # groups_per_step)
    dynamic_sampling: bool = True  # drop zero-variance groups (GRPO / RLOO)
    draw_all: bool = False  # DAPO: draw the whole budget at once and keep the first informative groups
    reward: str = "progress"  # progress (dense, default) | binary
    temperature: float = 1.0  # sampling temperature of the rollouts (and of the log-probabilities)
    lr: float = 1e-4  # AdamW learning rate
    weight_decay: float = 0.0  # AdamW weight decay
    grad_clip: float = 1.0  # gradient-norm clip
    epochs: int = 1  # passes over each batch (ratios leave 1 after the first)
    eps_low: float = 0.2  # lower clip of the ratio (asymmetric clip, DAPO)
    eps_high: float = 0.28  # upper clip of the ratio
    beta_kl: float = -1.0  # KL weight to the reference; < 0: algorithm default (PPO 0.1, GRPO / RLOO 0)
    scale_std: bool = False  # GRPO: divide advantages by the group std
    credit: str = "episode"  # episode (one advantage per episode) | stage (stage-level baseline, GRPO / RLOO)
    value_lr: float = 1e-3  # PPO value head
    freeze: str = "none"  # none | encoder | memory (train the decoder only); see TinyPlanner.freeze
    minibatch: int = 64  # sequences per forward/backward chunk (gradients accumulate)
    eval_every: int = 10  # steps between greedy evaluations on val seeds (0: never)
    eval_episodes: int = 64  # val episodes per evaluation
    save_every: int = 10  # steps between checkpoints (and at the end)
    seed: int = 0  # training seed: the train seeds and sampling seeds of every step, the PPO value head's init
    device: str = "auto"  # auto (cuda when available) | cpu | cuda[:N]
    threads: int = 0  # torch threads (0: torch's default)
    workers: int = 0  # envs in this many Ray workers (0: in this process); the planner stays here
    procs: int = 0  # envs in this many worker processes of this host (0: in this process)

    @property
    def groups_budget(self) -> int:
        """Groups drawn at most per step: ``max_groups_drawn``, or 3 x ``groups_per_step`` when it is 0."""
        return self.max_groups_drawn or 3 * self.groups_per_step

    @property
    def kl_weight(self) -> float:
        return self.beta_kl if self.beta_kl >= 0 else (0.1 if self.algo == "ppo" else 0.0)

    def check(self) -> None:
        from robosteer.registry import did_you_mean

        if self.algo not in ALGOS:
            raise RobosteerError(f"unknown algorithm {self.algo!r}{did_you_mean(self.algo, list(ALGOS))}")
        if self.reward not in REWARDS:
            raise RobosteerError(f"unknown reward {self.reward!r}{did_you_mean(self.reward, list(REWARDS))}")
        if self.freeze not in FREEZE:
            raise RobosteerError(f"unknown --freeze {self.freeze!r}{did_you_mean(self.freeze, list(FREEZE))}")
        if self.credit not in CREDITS:
            raise RobosteerError(f"unknown credit {self.credit!r}{did_you_mean(self.credit, list(CREDITS))}")
        if self.credit == "stage" and self.algo == "ppo":
            raise RobosteerError("--credit stage is for grpo and rloo (PPO's value head is already per call)")
        for t in resolve_tasks(self.task):
            get_task(t).check_difficulty(self.difficulty)
        if MemoryMode.parse(self.memory) is MemoryMode.none:
            raise RobosteerError("--memory none has no buffer to train; use standard, reset or no-fifo")
        if self.group_size < (2 if self.algo != "ppo" else 1):
            raise RobosteerError(f"--group-size must be >= 2 for {self.algo}, got {self.group_size}")
        if self.max_groups_drawn < 0:
            raise RobosteerError(f"--max-groups-drawn must be >= 0 (0: 3 x --groups), got {self.max_groups_drawn}")
        if self.procs < 0 or self.workers < 0:
            raise RobosteerError("--procs and --ray-workers must be >= 0")
        if self.procs and self.workers:
            raise RobosteerError("give --ray-workers or --procs, not both")
        for name in ("steps", "groups_per_step", "epochs", "minibatch"):
            if getattr(self, name) < 1:
                flag = "--groups" if name == "groups_per_step" else f"--{name.replace('_', '-')}"
                raise RobosteerError(f"{flag} must be >= 1, got {getattr(self, name)}")
        if self.groups_budget < self.groups_per_step:
            raise RobosteerError("--max-groups-drawn must be >= --groups")
        if self.lr <= 0 or self.temperature <= 0:
            raise RobosteerError("--lr and --temperature must be > 0")


RL_PRESETS: dict[str, RLConfig] = {
    # the trainer's defaults: K = 8, B = 4, temperature 1.0, lr 1e-4
    "default": RLConfig(),
    # the settings in which GRPO beats its SFT warm start (docs/results/grpo.md): 16 groups a step, at most 48
    # drawn, temperature 0.7, the frame memory frozen, 160 steps
    "study": RLConfig(steps=160, groups_per_step=16, max_groups_drawn=48, temperature=0.7, freeze="memory"),
    # one GPU: the recipe that lifts the README SFT recipe's warm start (docs/results/grpo.md): 64 groups of 8
    # kept a step from 192 drawn at once, temperature 1.0, every part trained (the memory encoder too), lr 3e-4,
    # stage-level credit, 40 steps; the learner's pass in chunks of 512 sequences (add --procs N to step the
    # envs in N processes)
    "gpu": RLConfig(steps=40, groups_per_step=64, max_groups_drawn=192, temperature=1.0, freeze="none", lr=3e-4,
                    credit="stage", draw_all=True, minibatch=512, device="cuda"),
}


def rl_preset(name: str) -> RLConfig:
    if name not in RL_PRESETS:
        from robosteer.registry import did_you_mean

        raise RobosteerError(f"unknown preset {name!r}{did_you_mean(name, list(RL_PRESETS))}")
    return RL_PRESETS[name]


__all__ = ["ALGOS", "CREDITS", "FREEZE", "REWARDS", "RLConfig", "RL_PRESETS", "rl_preset"]
