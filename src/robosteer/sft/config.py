"""Settings of the SFT trainer (``robosteer sft train``) and its named presets."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from robosteer.errors import RobosteerError
from robosteer.planners.tiny_config import TinyConfig


@dataclass
class SFTConfig:
    data: str = "runs/sft-data"  # dataset folder from `robosteer sft build`
    steps: int = 2500  # optimizer steps (the default recipe: about 70 min on a 2-core CPU, minutes on a GPU)
    batch_size: int = 64  # rows per step
    lr: float = 2e-3  # peak learning rate (AdamW)
    weight_decay: float = 0.01  # AdamW weight decay
    warmup: int = 100  # linear warm-up steps, then cosine decay to 10%
    grad_clip: float = 1.0  # gradient-norm clip
    eval_every: int = 250  # steps between validation passes (greedy decode on val rows)
    eval_rows: int = 192  # validation rows decoded per pass
    save_every: int = 500  # steps between checkpoints (and at the end)
    max_rows: int = 0  # use only the first N training rows (0: all), for the rows-vs-success curve
    balance_tasks: bool = False  # each epoch draws every task's rows equally often (a suite with uneven rows)
    init: str = ""  # start from this checkpoint's weights (its model config wins over ``tiny``), e.g. a curriculum
    seed: int = 0  # training seed: batch order and the new model's initialization (tiny / LoRA), see preset()
    threads: int = 0  # torch threads (0: torch's default)
    device: str = "auto"  # "auto" (cuda when available), "cpu", "cuda", "cuda:1", ...
    planner: str = "tiny"  # backend trained from scratch: tiny | hf (a Qwen-VL checkpoint + LoRA)
    tiny: TinyConfig = field(default_factory=TinyConfig)  # the tiny model (--tiny KEY=VALUE)
    hf: dict[str, Any] = field(default_factory=dict)  # HFConfig fields (model, lora_rank, ...) for planner=hf

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "SFTConfig":
        d = dict(d)
        saved_tiny = dict(d.pop("tiny", {}))
        saved_tiny.setdefault("text_conditioning", False)  # runs from before the conditioner existed
        saved_tiny.setdefault("temporal_attention", False)
        tiny = TinyConfig.from_dict(saved_tiny)
        return cls(**d, tiny=tiny)


SFT_PRESETS: dict[str, SFTConfig] = {
    # CI and first contact: a smaller model through the same code path, in seconds
    "quick": SFTConfig(steps=120, batch_size=16, warmup=20, eval_every=60, eval_rows=48, save_every=60,
                       tiny=TinyConfig(d_model=64, n_layers=2)),
    # the recipe of docs/results/sft.md: 2,500 steps of 64 rows. Across training seeds it gives the same model
    # (ButtonUnmaskSwap 0.737 +- 0.030 over 4 seeds); 1,250 steps of 32 rows swung from 0.22 to 0.42
    "default": SFTConfig(),
    # the SFT stage of `robosteer demo` (a quarter of the recipe's compute, about 17 minutes on 2 cores)
    "demo": SFTConfig(steps=1250, batch_size=32),
}


def preset(name: str, **overrides: Any) -> SFTConfig:
    """The named preset with ``overrides`` (fields of SFTConfig; None values are ignored; ``tiny`` is a dict of
    TinyConfig fields merged into the preset's, ``hf`` a dict of HFConfig fields). A given ``seed`` is the
    training seed: it orders the batches and initializes the new model (``tiny.seed`` / ``hf.seed``, unless
    those are given themselves), so two seeds are two independent runs of the recipe."""
    from robosteer.config import apply
    from robosteer.registry import did_you_mean

    if name not in SFT_PRESETS:
        raise RobosteerError(f"unknown preset {name!r}{did_you_mean(name, list(SFT_PRESETS))}")
    given = {k: v for k, v in overrides.items() if v is not None and k not in ("tiny", "hf")}
    tiny, hf = dict(overrides.get("tiny") or {}), dict(overrides.get("hf") or {})
    if "seed" in given:  # one training seed: the batch order and the initialization (unless set apart)
        tiny.setdefault("seed", given["seed"])
        if hf:  # the hf planner's settings (empty for the tiny planner)
            hf.setdefault("seed", given["seed"])
    cfg = apply(SFT_PRESETS[name], {**given, "tiny": tiny, "hf": hf})
    if cfg.planner not in ("tiny", "hf"):
        raise RobosteerError(f"sft trains the tiny or the hf planner, not {cfg.planner!r}")
    return cfg


__all__ = ["SFTConfig", "SFT_PRESETS", "preset"]
