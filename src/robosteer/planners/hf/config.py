"""Settings of the ``hf`` planner backend (``--hf KEY=VALUE``) and the prompt's frame limits."""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

from robosteer.errors import RobosteerError

MAX_WINDOW = 8
MAX_KEYFRAMES = 8
IMAGE_PAD = "<|image_pad|>"
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


# settings that existed once and lost to the decode loop in measurements (docs/hf-backend.md)
RETIRED = {"cache": "dynamic", "forced_prefix": False}
RETIRED_WHY = {"cache": "decode=graph replaced generate's static cache: 36 against 12 decisions/s at batch 64",
               "forced_prefix": "it changed outputs and gained nothing at batch 32"}


@dataclass
class HFConfig:
    model: str = ""  # a local checkpoint folder (or a hub id where the network allows)
    image_size: int = 256  # frames are resized to at most this many pixels a side (then the processor's rounding)
    lora_rank: int = 16  # as in the memory-planner paper
    lora_alpha: int = 32
    lora_dropout: float = 0.0  # 0 keeps the policy deterministic (resume == uninterrupted, batched == alone)
    target_modules: list[str] = field(default_factory=lambda: ["q_proj", "k_proj", "v_proj", "o_proj"])
    freeze_vision: bool = True  # LoRA on the language model only; False adds it to the vision attention too
    max_new_tokens: int = 48
    dtype: str = "auto"  # base weights: auto (bfloat16 on CUDA, float32 on CPU) | float32 | bfloat16
    attn_implementation: str = "sdpa"
    vision_cache: int = 2048  # frames whose visual embeddings are kept (a frozen tower sees each frame once); 0: off
    share_prefix: bool = True  # identical prompts in a batch (a GRPO group's first call) are prefilled once
    decode: str = "auto"  # hf: transformers' generate | graph: robosteer's loop over a static KV cache, one
    # decode step captured as a CUDA graph on CUDA (eager elsewhere); same tokens (tests), a fraction of the host
    # time | auto: graph on CUDA, hf elsewhere
    decode_cache_gib: float = 16.0  # decode=graph: the decode graphs (and static KV buffers) of earlier calls kept
    # for reuse, least recently used dropped first, up to this many GiB of buffers (the current call's always
    # kept; 0: none other); a rollout's calls cycle through a few batch buckets and prompt lengths, so most calls
    # replay a graph instead of capturing one. A gradient pass frees them all
    prefix_cache_gib: float = 0.0  # decode=graph with padding=right: keep the KV of each prompt's prefix (system,
    # task, keyframes: everything before the first recent frame) across calls, up to this many GiB (least recently
    # used dropped first), so a later call with the same prefix prefills only the rest; dropped whenever the
    # weights change (an optimizer step) and by a gradient pass; same outputs (tests) | 0: off
    grad_checkpointing: bool = False  # recompute the decoder layers' activations in backward (long prompts, big
    # minibatches: a 4B model's K=8 x B=4 step at minibatch 8 overflows 80 GB without it)
    vision_attention: str = "batched"  # batched: one SDPA call per vision layer for equal-size frames | hf:
    # transformers' loop of one call per frame (see robosteer.planners.hf.vision)
    compile_blocks: str = "none"  # none | inductor: the prefill (decode=graph) runs every decoder layer and vision
    # block under torch.compile, fusing the elementwise work between matmuls (H100: 30.7% -> 47.0% of the bf16
    # peak, docs/benchmarks.md); eager: dynamo tracing only (tests)
    compile_decode: str = "none"  # none | inductor: decode=graph's decode step runs the decoder layers under
    # torch.compile (static shapes: one compilation per batch bucket and cache length) and the CUDA graph
    # captures the fused kernels | eager: dynamo tracing only (tests)
    padding: str = "left"  # left: prompts left-padded under a padding mask (transformers' layout) | right: each
    # sequence from slot 0, padding after it, no mask (the causal attention kernel, forward and backward), for
    # decode=graph's prefill and for teacher forcing (SFT, RL log-probabilities); same outputs (tests)
    lora_rollout_dtype: str = "float32"  # float32 | model: sampling (no gradient) runs the adapter in the base
    # weights' dtype (a bfloat16 copy on GPU, refreshed every call): no float32 casts of activations; recorded
    # log-probabilities then differ from the learner's float32 recomputation at bfloat16 precision | merged:
    # sampling reads merged copies W + s*B@A of the adapted weights (rebuilt every call, one rounding to the
    # base dtype; the adapter branch is skipped): the base model's own kernels, no LoRA work at all; one more
    # copy of the adapted projections in memory (q/k/v/o of a 4B model: 1.9 GB in bf16)
    seed: int = 0  # LoRA initialization and the unseeded sampler

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "HFConfig":
        d = dict(d)
        for key, default in RETIRED.items():  # settings since removed: harmless at their old defaults
            if key in d and d.pop(key) != default:
                raise RobosteerError(f"hf setting {key!r} no longer exists ({RETIRED_WHY[key]})")
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            from robosteer.registry import did_you_mean

            k = sorted(unknown)[0]
            raise RobosteerError(f"unknown hf setting {k!r}{did_you_mean(k, sorted(names))}")
        cfg = cls(**d)
        cfg.target_modules = list(cfg.target_modules)
        if isinstance(cfg.decode_cache_gib, bool) or not isinstance(cfg.decode_cache_gib, (int, float)) \
                or not cfg.decode_cache_gib >= 0:
            raise RobosteerError(f"hf decode_cache_gib {cfg.decode_cache_gib!r}: use a number of GiB >= 0")
        if isinstance(cfg.prefix_cache_gib, bool) or not isinstance(cfg.prefix_cache_gib, (int, float)) \
                or not cfg.prefix_cache_gib >= 0:
            raise RobosteerError(f"hf prefix_cache_gib {cfg.prefix_cache_gib!r}: use a number of GiB >= 0")
        if cfg.lora_rank < 1 or cfg.image_size < 28 or cfg.max_new_tokens < 1:
            raise RobosteerError("hf settings: lora_rank >= 1, image_size >= 28 and max_new_tokens >= 1 needed")
        if cfg.vision_attention not in ("batched", "hf"):
            raise RobosteerError(f"hf vision_attention {cfg.vision_attention!r}: use batched or hf")
        for name in ("compile_blocks", "compile_decode"):
            if getattr(cfg, name) not in ("none", "inductor", "eager"):
                raise RobosteerError(f"hf {name} {getattr(cfg, name)!r}: use none, inductor or eager")
        if cfg.padding not in ("left", "right"):
            raise RobosteerError(f"hf padding {cfg.padding!r}: use left or right")
        if cfg.prefix_cache_gib > 0 and cfg.padding != "right":
            raise RobosteerError("hf prefix_cache_gib needs padding=right (kept prefixes start at slot 0)")
        if cfg.lora_rollout_dtype not in ("float32", "model", "merged"):
            raise RobosteerError(f"hf lora_rollout_dtype {cfg.lora_rollout_dtype!r}: use float32, model or merged")
        if cfg.decode not in ("auto", "hf", "graph"):
            raise RobosteerError(f"hf decode {cfg.decode!r}: use auto, hf or graph")
        if cfg.dtype not in ("auto", "float32", "bfloat16", "float16"):
            raise RobosteerError(f"hf dtype {cfg.dtype!r}: use auto, float32, bfloat16 or float16")
        return cfg


__all__ = ["CLIP_MEAN", "CLIP_STD", "HFConfig", "IMAGE_PAD", "MAX_KEYFRAMES", "MAX_WINDOW"]
