"""Named presets of the memory-planner study (``robosteer demo --preset NAME``)."""

from __future__ import annotations

from dataclasses import dataclass

from robosteer.envs.registry import SPLITS
from robosteer.errors import RobosteerError


@dataclass(frozen=True)
class StudyPreset:
    """What the memory-planner study runs: the SFT warm start, the GRPO conditions and their evaluation."""

    name: str
    sft_episodes: int  # oracle episodes per Permanence task for the SFT dataset
    sft_preset: str  # robosteer.sft.trainer preset
    sft_steps: int
    rl_steps: int
    group_size: int  # K episodes per seed
    groups: int  # B groups kept per step
    eval_sets: int  # disjoint test-seed sets every condition is evaluated on
    eval_episodes: int  # per set
    swap_free: float = 0.5  # SFT curriculum (see sft.dataset.build_dataset)
    rl_lr: float = 1e-4
    rl_epochs: int = 1
    task: str = "ButtonUnmaskSwap"
    ablations: tuple[str, ...] = ("reset", "no_fifo")  # buffer ablations, trained the same way as standard
    videos: int = 2  # episodes rendered per planner for the report
    suite_episodes: int = 50  # oracle and memoryless on every MemTable task (the report's per-task section)
    rl_init_step: int = 0  # RL starts from this SFT checkpoint (0: the last); the SFT row evaluates the same one
    rl_temperature: float = 1.0
    rl_freeze: str = "none"  # none | encoder | memory (RL trains the decoder only)
    rl_credit: str = "episode"  # episode | stage (RLConfig.credit)
    rl_max_groups_drawn: int = 0  # DAPO budget per step (0: 3 x groups)
    train_seeds: tuple[int, ...] = (0,)  # one SFT warm start, and GRPO conditions from it, per training seed
    device: str = "cpu"  # where the study's models train and evaluate (the gpu preset: cuda)
    procs: int = 0  # env worker processes of RL and evaluation (-1: the host's cores less two, at most 12)
    rl_draw_all: bool = False  # DAPO draws its whole budget in one batch (RLConfig.draw_all)
    rl_beta_kl: float = -1.0  # RLConfig.beta_kl (< 0: the algorithm's default)
    rl_scale_std: bool = False
    rl_reward: str = "progress"
    rl_minibatch: int = 64  # sequences per forward/backward chunk of the learner
    shared_sft: bool = False  # one SFT warm start (training seed 0's) for the GRPO conditions of every training seed
    ablation_seeds: tuple[int, ...] | None = None  # training seeds that train the buffer ablations (None: all)
    workers: int = 0  # processes training the GRPO conditions side by side (0: the caller's choice); the env
    # worker processes (procs) are shared among them

    def ablations_for(self, seed: int) -> tuple[str, ...]:
        """The buffer ablations training seed ``seed`` trains (beside its standard GRPO run)."""
        return tuple(self.ablations) if self.ablation_seeds is None or seed in self.ablation_seeds else ()


STUDY_PRESETS: dict[str, StudyPreset] = {
    # CI and first contact: every stage in a few minutes on two cores; the numbers are not meaningful
    "quick": StudyPreset("quick", sft_episodes=24, sft_preset="quick", sft_steps=120, rl_steps=2, group_size=4,
                         groups=1, eval_sets=5, eval_episodes=4, videos=1, suite_episodes=4),
    # the main job: at most about 20 minutes on a 2-core CPU
    "default": StudyPreset("default", sft_episodes=1000, sft_preset="demo", sft_steps=1250, rl_steps=20,
                           group_size=8, groups=4, eval_sets=5, eval_episodes=100, rl_lr=1e-4, rl_epochs=1),
    # all SFT data and the study's RL settings at the default preset's RL size (about 23 minutes); its SFT
    # checkpoints drive the hf rollout benchmark (benchmarks/bench_hf_rollout.py)
    "lite": StudyPreset("lite", sft_episodes=2000, sft_preset="demo", sft_steps=1250, rl_steps=20,
                        group_size=8, groups=8, eval_sets=5, eval_episodes=100, rl_init_step=1000,
                        rl_temperature=0.7, rl_freeze="memory", rl_max_groups_drawn=24),
    # the configuration in which GRPO beats its warm start: all SFT data, RL from SFT step 1,000 (room left
    # below the final checkpoint), 16 groups a step, temperature 0.7, the frame memory frozen, 160 steps per
    # condition, 5 x 200 test episodes. Hours on a 2-core CPU.
    "study": StudyPreset("study", sft_episodes=2000, sft_preset="demo", sft_steps=1250, rl_steps=160,
                         group_size=8, groups=16, eval_sets=5, eval_episodes=200, rl_lr=1e-4, rl_init_step=1000,
                         rl_temperature=0.7, rl_freeze="memory", rl_max_groups_drawn=48, train_seeds=(0, 1, 2)),
    # the main job on one GPU (chosen by itself where CUDA is present): the README's SFT recipe, GRPO from it with
    # three training seeds and the buffer ablations (RL as `train --preset gpu`), every row on 1,000 test
    # seeds; the five GRPO conditions train side by side on the one GPU (a tiny planner leaves it mostly idle)
    "gpu": StudyPreset("gpu", sft_episodes=2000, sft_preset="default", sft_steps=2500, rl_steps=40,
                       group_size=8, groups=64, eval_sets=5, eval_episodes=200, rl_lr=3e-4, rl_init_step=2000,
                       rl_temperature=1.0, rl_freeze="none", rl_credit="stage", rl_max_groups_drawn=192,
                       train_seeds=(0, 1, 2),
                       device="cuda", procs=-1, rl_draw_all=True, rl_minibatch=512, shared_sft=True,
                       ablation_seeds=(0,), workers=5),
}

BASELINES = ("oracle", "memoryless", "none")
LABELS = {"standard": "standard buffer", "reset": "buffer reset", "no_fifo": "no FIFO window"}
MEMORY_SEES = {"standard": "recent window + persistent keyframe buffer",
               "reset": "recent window; buffer cleared at every decision",
               "no_fifo": "keyframe buffer + current frame only"}


def get_preset(preset: str | StudyPreset) -> StudyPreset:
    if isinstance(preset, StudyPreset):
        return preset
    if preset not in STUDY_PRESETS:
        from robosteer.registry import did_you_mean

        raise RobosteerError(f"unknown preset {preset!r}{did_you_mean(preset, list(STUDY_PRESETS))}")
    return STUDY_PRESETS[preset]


def env_procs(p: StudyPreset, sharing: int = 1) -> int:
    """The preset's env worker processes on this host; with ``sharing`` jobs side by side, each job's share
    (at least one where the preset uses them)."""
    import os

    n = p.procs if p.procs >= 0 else max(0, min(12, (os.cpu_count() or 1) - 2))
    return n if sharing <= 1 or n == 0 else max(1, n // sharing)


def auto_preset() -> tuple[str, str]:
    """The memory study's preset when none is named, and why: ``gpu`` where torch sees CUDA, else ``default``."""
    import torch

    if torch.cuda.is_available():
        return "gpu", f"CUDA is available ({torch.cuda.get_device_name(0)})"
    return "default", "no CUDA device (the CPU preset; --preset gpu needs one)"


def check_device(p: StudyPreset) -> None:
    """A preset that needs CUDA, without it: one line naming the fix."""
    if p.device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise RobosteerError(f"--preset {p.name} trains on CUDA, but torch sees no CUDA device; run it on a GPU "
                                 "machine, or use --preset default (the CPU preset)")


def eval_seed_sets(n_sets: int, per_set: int) -> list[list[int]]:
    """Disjoint consecutive blocks of the test split's first ``n_sets * per_set`` seeds."""
    lo = SPLITS["test"][0]
    return [list(range(lo + j * per_set, lo + (j + 1) * per_set)) for j in range(n_sets)]


def condition_name(memory: str, seed: int = 0) -> str:
    """The study's name for the GRPO condition trained with buffer condition ``memory`` (training seed
    ``seed``)."""
    return seeded("grpo" if memory == "standard" else f"grpo-{memory.replace('_', '-')}", seed)


def seeded(name: str, seed: int) -> str:
    """A learned condition's name (and run folder) for training seed ``seed``: seed 0 keeps the plain name."""
    return name if seed == 0 else f"{name}-s{seed}"


__all__ = ["BASELINES", "LABELS", "MEMORY_SEES", "STUDY_PRESETS", "StudyPreset", "auto_preset", "check_device",
           "condition_name", "env_procs", "eval_seed_sets", "get_preset", "seeded"]
