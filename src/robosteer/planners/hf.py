"""The ``hf`` planner backend: a Qwen2.5-VL / Qwen3-VL checkpoint through transformers, LoRA through peft.

``HFPlanner(HFConfig(model="/path/to/Qwen3-VL-4B-Instruct"))`` (or ``--planner hf --model PATH`` on the CLI)
implements the same interface as the tiny backend, so SFT, ``train``, ``eval`` and ``probe`` run unchanged:

* prompts follow the MemER layout (:mod:`robosteer.planners.prompt`), rendered by the checkpoint's own chat
  template; each frame becomes ``<|vision_start|><|image_pad|>*n<|vision_end|>`` with ``n`` the merged patch
  count, and pixels are patchified here in NumPy with the checkpoint's ``preprocessor_config.json`` (patch and
  merge size, mean/std, pixel bounds): the same arrays as transformers' image processor, without torchvision
  (a test compares them). Patches are cached on each frame object, so a frame shown in many calls is
  processed once;
* ``generate`` is batched, left-padded and returns token ids with per-token log-probabilities; sampling draws
  from per-request generators when seeds are given (a group's episodes are reproducible alone or batched);
* ``logprobs`` / ``token_stats`` recompute them with gradient (only the completion positions get logits);
* LoRA (rank 16 by default, as in the seed) on the language model's attention projections; the vision tower
  stays frozen unless ``freeze_vision=False``; every base weight is frozen;
* the KL reference is the same weights with the adapter switched: the init adapter loaded a second time under
  the name ``reference`` (a few MB), or the adapter disabled when training starts from the base model. No
  second copy of the base weights is made;
* checkpoints hold the adapter only (``adapter/``) plus ``config.json`` naming the base model folder.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import math
import os
from collections import OrderedDict
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from robosteer.errors import RobosteerError
from robosteer.planners.base import (Completion, Planner, PlannerRequest, read_planner_config, register_planner,
                                     write_planner_config)
from robosteer.planners.prompt import KEYFRAME_HEADER, SYSTEM, WINDOW_HEADER
from robosteer.planners.scoring import TeacherForced

MAX_WINDOW = 8
MAX_KEYFRAMES = 8
IMAGE_PAD = "<|image_pad|>"
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


@dataclass
class HFConfig:
    model: str = ""  # a local checkpoint folder (or a hub id where the network allows)
    image_size: int = 256  # frames are resized to at most this many pixels a side (then the processor's rounding)
    lora_rank: int = 16
    lora_alpha: int = 32
    lora_dropout: float = 0.0  # 0 keeps the policy deterministic (resume == uninterrupted, batched == alone)
    target_modules: list[str] = field(default_factory=lambda: ["q_proj", "k_proj", "v_proj", "o_proj"])
    freeze_vision: bool = True  # LoRA on the language model only; False adds it to the vision attention too
    max_new_tokens: int = 48
    dtype: str = "auto"  # base weights: auto (bfloat16 on CUDA, float32 on CPU) | float32 | bfloat16
    attn_implementation: str = "sdpa"
    vision_cache: int = 2048  # frames whose visual embeddings are kept (a frozen tower sees each frame once); 0: off
    share_prefix: bool = True  # identical prompts in a batch (a GRPO group's first call) are prefilled once
    cache: str = "dynamic"  # KV cache of generate: dynamic | static (transformers compiles the decode step on CUDA)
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
    forced_prefix: bool = False  # the output's fixed opening ('{"current_subtask": "') goes in the prompt,
    # prefilled instead of decoded token by token (changes what an untrained model emits; off by default)
    vision_attention: str = "batched"  # batched: one SDPA call per vision layer for equal-size frames | hf:
    # transformers' loop of one call per frame (see robosteer.planners.hf_vision)
    compile_blocks: str = "none"  # none | inductor: the prefill (decode=graph) runs every decoder layer and vision
    # block under torch.compile, fusing the elementwise work between matmuls (H200: 23.6% -> 33.3% of bf16 peak,
    # benchmarks/results/hf_planner_h200_compile_prefill.json); eager: dynamo tracing only (tests)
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
        if cfg.cache not in ("dynamic", "static"):
            raise RobosteerError(f"hf cache {cfg.cache!r}: use dynamic or static")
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


# --------------------------------------------------------------------------------------------- images
def smart_resize(height: int, width: int, factor: int, min_pixels: int, max_pixels: int) -> tuple[int, int]:
    """Qwen2-VL's resize rule: both sides multiples of ``factor``, area within [min_pixels, max_pixels],
    aspect ratio kept as closely as possible."""
    h_bar = round(height / factor) * factor
    w_bar = round(width / factor) * factor
    if h_bar * w_bar > max_pixels:
        beta = math.sqrt((height * width) / max_pixels)
        h_bar = max(factor, math.floor(height / beta / factor) * factor)
        w_bar = max(factor, math.floor(width / beta / factor) * factor)
    elif h_bar * w_bar < min_pixels:
        beta = math.sqrt(min_pixels / (height * width))
        h_bar = math.ceil(height * beta / factor) * factor
        w_bar = math.ceil(width * beta / factor) * factor
    return h_bar, w_bar


class FrameProcessor:
    """uint8 [H, W, 3] -> (flat patches [gh*gw, 3*tp*p*p] float32, grid (1, gh, gw)), as Qwen's image
    processor lays them out (merge-window order, the frame repeated over the temporal patch)."""

    def __init__(self, pp: dict[str, Any], max_side: int):
        self.patch = int(pp.get("patch_size", 14))
        self.merge = int(pp.get("merge_size", 2))
        self.tp = int(pp.get("temporal_patch_size", 2))
        self.mean = np.asarray(pp.get("image_mean", CLIP_MEAN), np.float32)
        self.std = np.asarray(pp.get("image_std", CLIP_STD), np.float32)
        self.scale = float(pp.get("rescale_factor", 1 / 255))
        size = pp.get("size") or {}
        lo = pp.get("min_pixels", size.get("shortest_edge", 56 * 56))
        hi = pp.get("max_pixels", size.get("longest_edge", 28 * 28 * 1280))
        cap = max_side * max_side
        self.min_pixels, self.max_pixels = min(int(lo), cap), min(int(hi), cap)
        self.key = (self.patch, self.merge, self.tp, self.min_pixels, self.max_pixels)
        self.dim = 3 * self.tp * self.patch * self.patch  # values per patch
        self.patch_capacity = 512  # distinct frame contents whose patches are kept (1.5 MB each at 256 px)
        self._by_content: "OrderedDict[Any, tuple]" = OrderedDict()

    def tokens(self, h: int, w: int) -> int:
        """Merged visual tokens a frame of h x w pixels becomes."""
        rh, rw = smart_resize(h, w, self.patch * self.merge, self.min_pixels, self.max_pixels)
        return (rh // self.patch) * (rw // self.patch) // (self.merge * self.merge)

    def __call__(self, image: np.ndarray) -> tuple[np.ndarray, tuple[int, int, int]]:
        img = np.asarray(image)
        h, w = img.shape[:2]
        rh, rw = smart_resize(h, w, self.patch * self.merge, self.min_pixels, self.max_pixels)
        if (rh, rw) != (h, w):
            from PIL import Image

            img = np.asarray(Image.fromarray(img).resize((rw, rh), resample=Image.BICUBIC))
        x = (img.astype(np.float32) * self.scale - self.mean) / self.std  # [H, W, 3]
        x = x.transpose(2, 0, 1)
        p, m = self.patch, self.merge
        gh, gw = rh // p, rw // p
        x = x.reshape(3, gh // m, m, p, gw // m, m, p).transpose(1, 4, 2, 5, 0, 3, 6)
        x = np.broadcast_to(x[:, :, :, :, :, None], (*x.shape[:5], self.tp, p, p))
        return np.ascontiguousarray(x.reshape(gh * gw, 3 * self.tp * p * p)), (1, gh, gw)

    def cached(self, frame: Any) -> tuple[np.ndarray, tuple[int, int, int], Any]:
        """Patches of a frame object, computed once per frame content and processor settings, and the frame's
        key for the visual-embedding cache (None for a bare array, which is never cached).

        The key is the frame's content (shape and a 128-bit BLAKE2 digest of its pixels), not the object: the K
        episodes of a GRPO group render the same first frames as separate arrays, and those must share one
        tower pass and one prefill. The last :attr:`patch_capacity` distinct contents keep their patches."""
        store = getattr(frame, "_hf_patches", None)
        if store is not None and store[0] == self.key:
            return store[1]
        if not hasattr(frame, "image"):
            patches, grid = self(frame)
            return patches, grid, None
        arr = np.ascontiguousarray(frame.image)
        key = (arr.shape, hashlib.blake2b(arr.data, digest_size=16).digest())
        out = self._by_content.get(key)
        if out is None:
            patches, grid = self(arr)
            out = (patches, grid, key)
            self._by_content[key] = out
            while len(self._by_content) > self.patch_capacity:
                self._by_content.popitem(last=False)
        else:
            self._by_content.move_to_end(key)
        try:
            frame._hf_patches = (self.key, out)
        except AttributeError:
            pass
        return out


class VisionCache:
    """Visual embeddings by frame for a frozen vision tower.

    Installed over the inner model's ``get_image_features``: before each forward the planner names the frames
    of the batch (``expect(keys)``, one per image, None for an uncacheable one); the tower then runs only on
    frames not seen before, and the per-image embeddings (and Qwen3-VL's deepstack features) are assembled
    in the batch's order. Each image is encoded on its own by the tower (attention never crosses images), so
    a cached embedding is the one a fresh pass would compute (a test compares them). Least recently used
    frames are dropped beyond ``capacity``.
    """

    def __init__(self, inner: Any, capacity: int):
        self.inner, self.capacity = inner, capacity
        self.original = inner.get_image_features
        self.store: "OrderedDict[int, tuple[Tensor, list[Tensor] | None]]" = OrderedDict()
        self.keys: list[int | None] | None = None
        self.packed = False  # pixel_values hold only the frames missing from the store (in batch order)
        self.out_type: Any = None
        self.ds_per_image = False
        self.hits = self.misses = 0
        inner.get_image_features = self

    def expect(self, keys: list[int | None] | None, packed: bool = False) -> None:
        """Name the next forward's frames; ``packed``: its pixel_values carry only the patches of the frames
        :meth:`missing` lists (the rest never leave the host)."""
        self.keys, self.packed = keys, packed and keys is not None

    def missing(self, keys: list[Any]) -> list[bool]:
        """Which of a batch's frames the tower must encode: unkeyed ones, and the first of each key that is
        not in the store (a repeat later in the batch reuses that first one's output)."""
        seen: set = set()
        out = []
        for k in keys:
            new = k is None or (k not in self.store and k not in seen)
            if k is not None and new:
                seen.add(k)
            out.append(new)
        return out

    def __call__(self, pixel_values: Tensor, image_grid_thw: Tensor, **kwargs: Any) -> Any:
        keys, self.keys = self.keys, None
        packed, self.packed = self.packed, False
        merge2 = self.inner.visual.spatial_merge_size ** 2
        if keys is None or len(keys) != len(image_grid_thw) or self._tower_trains():
            if packed:
                raise RuntimeError("vision cache: packed pixel values need the frame keys of this forward")
            return self.original(pixel_values, image_grid_thw, **kwargs)
        n_patch = image_grid_thw.prod(-1).tolist()
        starts = np.concatenate([[0], np.cumsum(n_patch)]).tolist()
        need = self.missing(keys)
        todo = [i for i, n in enumerate(need) if n]
        fresh: dict[int, tuple[Tensor, list[Tensor] | None]] = {}
        if todo:
            if packed:
                pix = pixel_values
                if pix.shape[0] != sum(n_patch[i] for i in todo):
                    raise RuntimeError("vision cache: packed pixel values do not match the missing frames")
            else:
                pix = torch.cat([pixel_values[starts[i] : starts[i + 1]] for i in todo])
            with torch.no_grad():
                out = self.original(pix, image_grid_thw[todo], **kwargs)
            self.out_type = type(out)
            embeds = list(out.pooler_output)
            ds = getattr(out, "deepstack_features", None)
            sizes = [int(n_patch[i]) // merge2 for i in todo]
            # deepstack features: one [tokens, d] tensor per layer (transformers 5.17), or already split per
            # image (later 5.x); the output keeps the format the model's own code returns
            self.ds_per_image = ds is not None and isinstance(ds[0], (tuple, list))
            ds_split = ([layer if self.ds_per_image else torch.split(layer, sizes) for layer in ds]
                        if ds is not None else None)
            for j, i in enumerate(todo):
                fresh[i] = (embeds[j].detach(), [d[j].detach() for d in ds_split] if ds_split is not None else None)
        self.misses += len(todo)
        self.hits += len(keys) - len(todo)
        parts = []
        first: dict[Any, tuple[Tensor, list[Tensor] | None]] = {}  # this batch's new keys
        for i, k in enumerate(keys):
            if i in fresh:
                parts.append(fresh[i])
                if k is not None:
                    first[k] = fresh[i]
                    if self.capacity > 0:
                        self.store[k] = fresh[i]
            elif k in first:
                parts.append(first[k])
            else:
                self.store.move_to_end(k)
                parts.append(self.store[k])
        while len(self.store) > self.capacity:
            self.store.popitem(last=False)
        deep = None
        if parts[0][1] is not None:
            per_layer = [[p[1][layer] for p in parts] for layer in range(len(parts[0][1]))]
            deep = [tuple(x) if self.ds_per_image else torch.cat(x) for x in per_layer]
        fields_ = {"pooler_output": tuple(p[0] for p in parts)}
        if deep is not None:
            fields_["deepstack_features"] = deep
        return self.out_type(**fields_)

    def _tower_trains(self) -> bool:
        return any(q.requires_grad for q in self.inner.visual.parameters())

    def clear(self) -> None:
        self.store.clear()


def _resolve_model_path(model: str) -> str:
    if not model:
        raise RobosteerError("the hf planner needs a model: --model PATH (a local Qwen2.5-VL / Qwen3-VL folder; "
                             "`robosteer hf tiny-model --out DIR` writes a small random one)")
    p = Path(model).expanduser()
    if p.is_dir():
        if not (p / "config.json").is_file():
            raise RobosteerError(f"--model {model}: no config.json in that folder (not a transformers checkpoint)")
        return str(p.resolve())
    if p.exists() or model.startswith((".", "/", "~")) or model.count("/") != 1:
        raise RobosteerError(f"--model {model}: no such checkpoint folder")
    return model  # a hub id: only works where the network allows


BANNED = -1e9  # logit added to tokens the policy may not emit (finite: entropy stays defined)


def _ban(logits: Tensor, banned: Tensor) -> Tensor:
    """``logits`` [..., V] with the vision placeholder tokens pushed to ``BANNED`` (never emitted: a
    placeholder inside a completion would be read as an image slot when the completion is scored)."""
    return logits.index_fill(-1, banned.to(logits.device), BANNED) if banned.numel() else logits


def _compile_forwards(modules: list, backend: str, dynamic: bool | None) -> list[tuple]:
    """``(module, had its own forward, that forward, its torch.compile'd version)`` for each module."""
    import torch._dynamo

    torch._dynamo.config.cache_size_limit = max(torch._dynamo.config.cache_size_limit, 256)
    return [(m, "forward" in m.__dict__, m.forward, torch.compile(m.forward, backend=backend, dynamic=dynamic))
            for m in modules]


@contextlib.contextmanager
def _swapped_forwards(pairs: list[tuple]) -> Iterator[None]:
    """Within: each module of ``pairs`` (from :func:`_compile_forwards`) runs its compiled forward."""
    for m, _, _, fast in pairs:
        m.forward = fast
    try:
        yield
    finally:
        for m, own, fwd, _ in pairs:
            if own:
                m.forward = fwd
            else:
                del m.forward


class _Pick:
    """A logits processor for ``generate`` that chooses each next token itself (greedy, or sampled from a
    per-row generator) and records its log-probability under ``log_softmax(logits / temperature)``; it masks
    every other token so the greedy step of ``generate`` takes the choice.

    Choices stay on the logits' device (no copy to the host per step) except where sampling draws on CPU
    generators: on CPU always, and on CUDA when no seeds are given. Seeded sampling on CUDA uses one CUDA
    generator per row (Gumbel-max with exponential noise), so a row's tokens depend on its seed only, never on
    the batch around it; they differ from the CPU draws of the same seed."""

    def __init__(self, sample: bool, temperature: float, seeds: list[int] | None,
                 shared: torch.Generator, banned: Tensor):
        self.sample, self.t, self.seeds, self.shared, self.banned = sample, temperature, seeds, shared, banned
        self.gens: list[torch.Generator] | None = None
        self.ids: list[Tensor] = []
        self.lps: list[Tensor] = []

    def _generators(self, device: torch.device) -> list[torch.Generator] | None:
        if self.gens is None and self.seeds is not None:
            self.gens = [torch.Generator(device=device).manual_seed(int(s)) for s in self.seeds]
        return self.gens

    def __call__(self, input_ids: Tensor, scores: Tensor) -> Tensor:
        nxt = self.choose(scores)
        out = torch.full_like(scores, float("-inf"))
        out.scatter_(1, nxt[:, None], 0.0)
        return out

    def choose(self, scores: Tensor) -> Tensor:
        """[B] the next token of each row from its logits [B, V] (recorded with its log-probability)."""
        if self.banned.device != scores.device:  # moved once: a blocking copy each step would wait for the GPU
            self.banned = self.banned.to(scores.device)
        scores = _ban(scores.float(), self.banned)
        logp = F.log_softmax(scores / (self.t if self.sample else 1.0), dim=-1)
        if not self.sample:  # greedy
            nxt = logp.argmax(-1)
        elif logp.is_cuda and self.seeds is not None:  # argmax(log p - log E), E ~ Exp(1): a draw from p
            gens = self._generators(logp.device)
            noise = torch.stack([torch.empty(logp.shape[1], device=logp.device).exponential_(generator=g)
                                 for g in gens])
            nxt = (logp - noise.log()).argmax(-1)
        else:  # CPU generators (the same tokens on any device, up to the logits)
            cpu = logp.cpu()
            gens = self._generators(torch.device("cpu"))
            if gens is not None:
                nxt = torch.stack([torch.multinomial(cpu[i].exp(), 1, generator=g)[0] for i, g in enumerate(gens)])
            else:
                nxt = torch.multinomial(cpu.exp(), 1, generator=self.shared)[:, 0]
            nxt = nxt.to(logp.device)
        self.ids.append(nxt)
        self.lps.append(logp.gather(1, nxt[:, None])[:, 0])
        return nxt


@register_planner("hf")
class HFPlanner(TeacherForced, Planner):
    """The ``hf`` backend. ``HFPlanner(model=PATH)`` starts a fresh LoRA; ``HFPlanner.load(dir)`` restores."""

    shares_reference = True  # the RL trainer asks reference_for(init) instead of loading a second model

    def __init__(self, cfg: HFConfig | None = None, adapter: str | Path | None = None, **overrides: Any):
        self.cfg = cfg or HFConfig.from_dict(overrides)
        from transformers import AutoModelForImageTextToText, AutoTokenizer
        from transformers.utils import logging as hf_logging

        hf_logging.disable_progress_bar()
        hf_logging.set_verbosity_error()
        path = _resolve_model_path(self.cfg.model)
        try:
            tokenizer = AutoTokenizer.from_pretrained(path)
            base = AutoModelForImageTextToText.from_pretrained(path, dtype=self._dtype(),
                                                               attn_implementation=self.cfg.attn_implementation)
        except (OSError, ValueError, KeyError) as e:
            raise RobosteerError(f"cannot load --model {self.cfg.model}: {str(e).splitlines()[0][:200]}") from None
        pp_file = Path(path) / "preprocessor_config.json"
        self._setup(base, tokenizer, json.loads(pp_file.read_text()) if pp_file.is_file() else {}, adapter)

    @classmethod
    def from_parts(cls, base: Any, tokenizer: Any, preprocessor: dict[str, Any], cfg: HFConfig | None = None,
                   adapter: str | Path | None = None) -> "HFPlanner":
        """A planner around a model already in memory (benchmarks build a random 4B model on the GPU)."""
        self = cls.__new__(cls)
        self.cfg = cfg or HFConfig(model="(in memory)")
        self._setup(base, tokenizer, preprocessor, adapter)
        self.device = next(base.parameters()).device
        return self

    def _dtype(self) -> torch.dtype:
        return {"auto": torch.float32, "float32": torch.float32, "bfloat16": torch.bfloat16,
                "float16": torch.float16}[self.cfg.dtype]

    def _setup(self, base: Any, tokenizer: Any, preprocessor: dict[str, Any], adapter: str | Path | None) -> None:
        from transformers import GenerationConfig

        self.tokenizer = tokenizer
        self.frames = FrameProcessor(preprocessor, self.cfg.image_size)
        vocab = self.tokenizer.get_vocab()
        self.image_token_id = int(base.config.image_token_id)
        self.vision_start_id = int(vocab.get("<|vision_start|>", getattr(base.config, "vision_start_token_id", -1)))
        self.pad_id = int(self.tokenizer.pad_token_id if self.tokenizer.pad_token_id is not None
                          else vocab.get("<|endoftext|>", 0))
        self.eos_ids = sorted({vocab[t] for t in ("<|im_end|>", "<|endoftext|>") if t in vocab}
                              | ({int(self.tokenizer.eos_token_id)} if self.tokenizer.eos_token_id is not None else set()))
        self.end_id = vocab.get("<|im_end|>", self.eos_ids[0])  # appended to SFT targets (the chat turn end)
        self.banned = torch.tensor(sorted({vocab[t] for t in ("<|image_pad|>", "<|video_pad|>", "<|vision_start|>",
                                                               "<|vision_end|>") if t in vocab}), dtype=torch.long)
        # our own decoding settings only: a checkpoint's generation_config.json (sampling, repetition penalty)
        # must not change what the policy emits or the log-probabilities we record
        base.generation_config = GenerationConfig(do_sample=False, eos_token_id=self.eos_ids, pad_token_id=self.pad_id,
                                                  max_new_tokens=self.cfg.max_new_tokens)
        for p in base.parameters():
            p.requires_grad_(False)
        if self.cfg.grad_checkpointing:  # active in train mode only (transformers' rule); non-reentrant: no
            # input needs requires_grad for the LoRA weights inside a checkpointed layer to get gradients
            kw = {"use_reentrant": False}
            if hasattr(base, "activation_checkpointing_enable"):  # the name from 5.2x on
                base.activation_checkpointing_enable(activation_checkpointing_kwargs=kw)
            else:
                base.gradient_checkpointing_enable(gradient_checkpointing_kwargs=kw)
        from peft import LoraConfig, PeftModel, get_peft_model

        if adapter is not None:
            self.model = PeftModel.from_pretrained(base, str(adapter), is_trainable=True)
        else:
            torch.manual_seed(self.cfg.seed)
            lcfg = LoraConfig(r=self.cfg.lora_rank, lora_alpha=self.cfg.lora_alpha, lora_dropout=self.cfg.lora_dropout,
                              target_modules=self._target_regex(), bias="none")
            self.model = get_peft_model(base, lcfg)
        self.model.eval()
        self._gen = torch.Generator().manual_seed(self.cfg.seed + 1)
        self.device = torch.device("cpu")
        self._text_cache: dict[tuple, list[int]] = {}
        self.prefix_ids = self._forced_prefix() if self.cfg.forced_prefix else []
        self.prefix_text = self.tokenizer.decode(self.prefix_ids) if self.prefix_ids else ""
        inner = self.model.base_model.model.model
        if self.cfg.vision_attention == "batched" and hasattr(inner, "visual"):
            from robosteer.planners.hf_vision import batch_vision_attention

            batch_vision_attention(inner.visual)
        self.vision_cache = (VisionCache(inner, self.cfg.vision_cache) if self.cfg.vision_cache > 0
                             and self.cfg.freeze_vision and hasattr(inner, "get_image_features") else None)

    def _forced_prefix(self) -> list[int]:
        """The token ids every valid output starts with: the longest common prefix of the tokenized outputs
        of every verb and object (so the boundary is a token boundary whatever follows)."""
        from robosteer.planners.contract import format_output
        from robosteer.planners.grammar import OBJECTS, VERBS

        outs = [self.tokenizer(format_output(f"{v}{o} at <12, 345>", [1]), add_special_tokens=False)["input_ids"]
                for v in VERBS for o in OBJECTS]
        n = 0
        while all(len(o) > n and o[n] == outs[0][n] for o in outs):
            n += 1
        return list(outs[0][:n])

    def _target_regex(self) -> str:
        names = "|".join(sorted(set(self.cfg.target_modules)))
        rx = rf".*language_model\..*\.({names})"
        if not self.cfg.freeze_vision:
            rx += r"|.*visual\.blocks\..*\.attn\.(qkv|proj)"
        return rx

    def to(self, device: str | torch.device) -> "HFPlanner":
        """Move to ``device``; with ``dtype=auto`` base weights become bfloat16 on CUDA (LoRA stays float32)."""
        self.device = torch.device(device)
        if self.cfg.dtype == "auto" and self.device.type == "cuda":
            for name, p in self.model.named_parameters():
                if "lora_" not in name:
                    p.data = p.data.to(torch.bfloat16)
        self.model.to(self.device)
        self.clear_caches(vision=False)  # graphs, buffers and prefixes of the old placement: never read again
        return self

    def clear_caches(self, vision: bool = True, graphs: bool = True) -> None:
        """Drop what earlier calls kept: kept prompt prefixes, (with ``graphs``) decode graphs and static KV
        buffers and (with ``vision``) the frames' visual embeddings. A gradient pass and :meth:`to` do this
        themselves (not the frames, which a frozen tower never changes); call it after editing weights through
        ``.data``, which the prefixes' weight check cannot see."""
        if graphs and getattr(self, "_loop", None) is not None:
            self._loop.release()
        if getattr(self, "_prefixes", None) is not None:
            self._prefixes.clear()
        if vision and self.vision_cache is not None:
            self.vision_cache.clear()

    # ------------------------------------------------------------------ inputs
    def _messages(self, r: PlannerRequest, nk: int, nw: int) -> list[dict]:
        content: list[dict] = [{"type": "text", "text": f"Task: {r.instruction}\n{KEYFRAME_HEADER}\n"}]
        for k in range(nk):
            content += [{"type": "text", "text": f"Keyframe {k + 1}: "}, {"type": "image"}, {"type": "text", "text": "\n"}]
        if not nk:
            content.append({"type": "text", "text": "(none)\n"})
        content.append({"type": "text", "text": f"{WINDOW_HEADER}\n"})
        for k in range(nw):
            content += [{"type": "text", "text": f"Frame {k + 1}: "}, {"type": "image"}]
            if k + 1 < nw:
                content.append({"type": "text", "text": "\n"})
        return [{"role": "system", "content": SYSTEM}, {"role": "user", "content": content}]

    def _encode(self, r: PlannerRequest) -> tuple[list[int], list[np.ndarray], list[tuple[int, int, int]], list]:
        """Prompt token ids (image pads expanded), patches, grids and frame keys of one request."""
        kf, win = list(r.keyframes[-MAX_KEYFRAMES:]), list(r.window[-MAX_WINDOW:])
        vis = [self.frames.cached(f) for f in kf + win]
        grids = [g for _, g, _ in vis]
        key = (r.instruction, len(kf), len(win), tuple(grids))
        ids = self._text_cache.get(key)
        if ids is None:
            text = self.tokenizer.apply_chat_template(self._messages(r, len(kf), len(win)), tokenize=False,
                                                      add_generation_prompt=True)
            pieces = text.split(IMAGE_PAD)
            if len(pieces) != len(grids) + 1:
                raise RobosteerError(f"the chat template of {self.cfg.model} rendered {len(pieces) - 1} image "
                                     f"placeholders for {len(grids)} frames")
            m2 = self.frames.merge ** 2
            text = pieces[0] + "".join(IMAGE_PAD * (g[1] * g[2] // m2) + s for g, s in zip(grids, pieces[1:]))
            ids = list(self.tokenizer(text, add_special_tokens=False)["input_ids"])
            if len(self._text_cache) > 4096:
                self._text_cache.clear()
            self._text_cache[key] = ids
        if self.prefix_ids:
            ids = ids + self.prefix_ids
        return ids, [p for p, _, _ in vis], grids, [k for _, _, k in vis]

    def _batch(self, requests: list[PlannerRequest], completions: list[list[int]] | None = None,
               pack: bool = True) -> tuple[dict[str, Tensor], int]:
        """Model inputs for a batch: prompts left-padded; with ``completions``, each prompt followed by its
        completion minus the last token, right-padded (teacher forcing). Returns (inputs, prompt width).
        With the vision cache on (and ``pack``), only the patches of frames it lacks are copied to the device;
        the next forward must be this batch's."""
        enc = [self._encode(r) for r in requests]
        p = max(len(e[0]) for e in enc)
        t = 0 if completions is None else max(1, max(len(c) for c in completions)) - 1
        b = len(requests)
        ids = torch.full((b, p + t), self.pad_id, dtype=torch.long)
        mask = torch.zeros((b, p + t), dtype=torch.long)
        for i, (e, _, _, _) in enumerate(enc):
            ids[i, p - len(e) : p] = torch.tensor(e, dtype=torch.long)
            mask[i, p - len(e) : p] = 1
            if completions is not None:
                c = completions[i][:-1]
                if c:
                    ids[i, p : p + len(c)] = torch.tensor(c, dtype=torch.long)
                    mask[i, p : p + len(c)] = 1
        dev = self.device
        inputs = {"input_ids": ids.to(dev), "attention_mask": mask.to(dev),
                  "mm_token_type_ids": (ids == self.image_token_id).long().to(dev),
                  **self._vision_inputs([k for e in enc for k in e[3]], [x for e in enc for x in e[1]],
                                        [g for e in enc for g in e[2]], pack)}
        return inputs, p

    def _vision_inputs(self, keys: list, patches: list[np.ndarray], grids: list, pack: bool = True) -> dict[str, Tensor]:
        """``pixel_values`` and ``image_grid_thw`` of the next forward's frames, which are named to the vision
        cache; with the cache on (and ``pack``) only the patches of frames it lacks go to the device."""
        pack = pack and self.vision_cache is not None  # the cache exists only over a frozen tower
        if pack:
            need = self.vision_cache.missing(keys)
            patches = [x for x, n in zip(patches, need) if n]
        if self.vision_cache is not None:
            self.vision_cache.expect(keys, packed=pack)
        pix = np.concatenate(patches) if patches else np.zeros((0, self.frames.dim), np.float32)
        dt = next(q for n, q in self.model.named_parameters() if "lora_" not in n).dtype
        return {"pixel_values": torch.from_numpy(pix).to(self.device, dt),
                "image_grid_thw": torch.tensor(grids, dtype=torch.long).reshape(-1, 3).to(self.device)}

    # ------------------------------------------------------------------ interface
    @torch.no_grad()
    def generate(self, requests: list[PlannerRequest], sample: bool = False, temperature: float = 1.0,
                 seeds: list[int] | None = None) -> list[Completion]:
        if not requests:
            return []
        self.check_sampling(sample, temperature)
        if not sample:  # greedy: identical decisions (a group's first call) are decoded once
            keys = [self._request_key(r) for r in requests]
            first: dict = {}
            for i, k in enumerate(keys):
                if k is not None:
                    first.setdefault(k, i)
            uniq = sorted(set(first.values()) | {i for i, k in enumerate(keys) if k is None})
            if len(uniq) < len(requests):
                done = dict(zip(uniq, self._generate([requests[i] for i in uniq], False, temperature, None)))
                picked = [done[i if keys[i] is None else first[keys[i]]] for i in range(len(requests))]
                return [Completion(c.text, list(c.token_ids), list(c.logprobs)) for c in picked]
        return self._generate(requests, sample, temperature, seeds)

    def _distinct(self, requests: list[PlannerRequest], share: bool) -> list[int]:
        """Which distinct prompt each request is (requests with the same key share one; every request is its
        own when not ``share`` or when a frame has no key)."""
        slot: dict[Any, int] = {}
        index = []
        for i, r in enumerate(requests):
            key = self._request_key(r) if share else None
            index.append(slot.setdefault(("alone", i) if key is None else key, len(slot)))
        return index

    def _positions(self, r: PlannerRequest) -> np.ndarray:
        """``[3, L]`` M-RoPE positions of a request's prompt, from the model's own ``get_rope_index`` run once
        per prompt layout (instruction, frame counts and grids, forced prefix) on the CPU; a batch then needs
        no per-image loop on the GPU."""
        ids, _, grids, _ = self._encode(r)
        key = (r.instruction, len(r.keyframes[-MAX_KEYFRAMES:]), len(r.window[-MAX_WINDOW:]), tuple(grids),
               tuple(self.prefix_ids))
        cache = self.__dict__.setdefault("_pos_cache", {})
        pos = cache.get(key)
        if pos is None:
            from robosteer.planners.hf_decode import rope_positions

            pos = rope_positions(self.model.base_model.model.model, ids, self.image_token_id, grids)
            if len(cache) > 4096:
                cache.clear()
            cache[key] = pos
        return pos

    def _prefill(self, requests: list[PlannerRequest], index: list[int],
                 layout: str = "left") -> tuple[dict[str, Tensor], Any, Tensor, Tensor]:
        """Prefill every distinct prompt (``index`` from :meth:`_distinct`) but its last token once.
        Returns (the distinct prompts' left-padded inputs, their KV cache, its prefix mask ``[U, W]``: which
        cache slots hold prompt tokens, ``[U]`` the M-RoPE position of each prompt's last token).

        ``layout="left"``: the cache is the left-padded prompts' (``W = P - 1``), computed under their padding
        mask. ``"right"``: each prompt starts at slot 0 and the padding follows it (``W`` rounded up to a
        multiple of 64, so similar batches share a shape); the forward then needs no mask at all, only causal
        attention, since no prompt token can see a pad; the pads' own outputs are never read."""
        firsts = sorted({v: i for i, v in reversed(list(enumerate(index)))}.items())
        reqs = [requests[i] for _, i in firsts]
        rows = [self._positions(r) for r in reqs]
        if not all((q[:, -1] == q[0, -1]).all() for q in rows):
            raise RobosteerError("hf: the prompt does not end in a text token (its M-RoPE components differ)")
        last = torch.tensor([int(q[0, -1]) for q in rows], dtype=torch.long)
        if layout == "right" and self.cfg.prefix_cache_gib > 0:
            return (*self._prefill_cached(reqs, rows), last)
        inputs, _ = self._batch(reqs)
        ids, mask, mm = inputs["input_ids"], inputs["attention_mask"], inputs["mm_token_type_ids"]
        u, p = ids.shape
        if layout == "right":
            n = mask.sum(1) - 1  # prompt tokens to prefill, per row
            w = -(-int(n.max()) // 64) * 64
            col = torch.arange(w, device=ids.device)
            keep = col[None, :] < n[:, None]
            src = (p - 1 - n)[:, None] + col[None, :]  # row i's prompt starts at column p - 1 - n_i
            src = src.clamp(max=p - 1)
            ids_in = torch.where(keep, ids.gather(1, src), self.pad_id)
            mm_in = torch.where(keep, mm.gather(1, src), 0)
            mask_in, prefix = None, keep.long()
            pos = np.zeros((3, u, w), np.int64)
            for i, q in enumerate(rows):
                pos[:, i, : q.shape[1] - 1] = q[:, :-1]
        else:
            ids_in, mm_in, mask_in = ids[:, :-1], mm[:, :-1], mask[:, :-1]
            prefix = mask_in
            pos = np.zeros((3, u, p - 1), np.int64)
            for i, q in enumerate(rows):
                pos[:, i, p - q.shape[1] : p - 1] = q[:, :-1]
        with torch.no_grad(), self._compiled_blocks():
            out = self.model(input_ids=ids_in, attention_mask=mask_in, mm_token_type_ids=mm_in,
                             position_ids=torch.from_numpy(pos).to(self.device),
                             pixel_values=inputs["pixel_values"], image_grid_thw=inputs["image_grid_thw"],
                             use_cache=True, logits_to_keep=1)
        return inputs, getattr(out, "cache", None) or getattr(out, "past_key_values", None), prefix, last

    def _prefix_store(self) -> Any:
        from robosteer.planners.hf_prefix import PrefixStore

        store = getattr(self, "_prefixes", None)
        if store is None:
            store = self._prefixes = PrefixStore(0)
        store.max_bytes = int(self.cfg.prefix_cache_gib * 2**30)
        store.check(getattr(self, "_ident_now", None) or ())
        return store

    def _segment_forward(self, enc: list, rows: list[np.ndarray], lo: list[int], hi: list[int],
                         past: tuple[list[Tensor], list[Tensor], list[int]] | None = None) -> tuple[Any, Tensor]:
        """One forward over tokens ``lo[i]:hi[i]`` of each encoded prompt (right-padded, width rounded up to 64),
        with the images whose tokens lie there; ``past`` = (per-layer keys and values ``[U, kv_heads, P, d]``,
        each row's valid past length): each row attends to its own first ``len`` past slots. The lists of
        ``past`` are emptied (set to None) as the cache copies them, so the padded past is not held twice.
        Returns the cache (past slots then this segment's) and the ``[U, P + S]`` mask of its valid slots
        (``P = 0`` without past), on the planner's device."""
        from transformers import DynamicCache

        u = len(enc)
        s = -(-max(h - l for l, h in zip(lo, hi)) // 64) * 64
        ids_in = torch.full((u, s), self.pad_id, dtype=torch.long)
        pos = np.zeros((3, u, s), np.int64)
        keys, patches, grids = [], [], []
        for i, ((ids, pix, grid, fkeys), q) in enumerate(zip(enc, rows)):
            seg = torch.tensor(ids[lo[i] : hi[i]], dtype=torch.long)
            ids_in[i, : len(seg)] = seg
            pos[:, i, : len(seg)] = q[:, lo[i] : hi[i]]
            img = np.asarray(ids) == self.image_token_id
            starts = np.flatnonzero(img & ~np.r_[False, img[:-1]])  # each image's first token
            for j, t in enumerate(starts):
                if lo[i] <= t < hi[i]:
                    keys.append(fkeys[j]), patches.append(pix[j]), grids.append(grid[j])
        dev = self.device
        p, plen, kw = 0, [0] * u, {}
        if past is not None:  # consumed: each layer's padded past is released once the cache holds its copy
            pk, pv, plen = past
            p = pk[0].shape[2]
            cache = DynamicCache()
            for layer in range(len(pk)):
                k, v, pk[layer], pv[layer] = pk[layer], pv[layer], None, None
                cache.update(k, v, layer)
                del k, v
            kw[self._cache_kwarg] = cache
        mask = torch.zeros((u, p + s), dtype=torch.long)
        for i in range(u):
            mask[i, : plen[i]] = 1
            mask[i, p : p + hi[i] - lo[i]] = 1
        mask = mask.to(dev)
        if grids:  # a segment without images (a prefix of text only) passes none
            kw.update(self._vision_inputs(keys, patches, grids))
        elif self.vision_cache is not None:
            self.vision_cache.expect(None)
        with torch.no_grad(), self._compiled_blocks():
            # without a past no mask at all: right padding under causal attention (see _prefill)
            out = self.model(input_ids=ids_in.to(dev), attention_mask=None if past is None else mask,
                             mm_token_type_ids=(ids_in == self.image_token_id).long().to(dev),
                             position_ids=torch.from_numpy(pos).to(dev), use_cache=True, logits_to_keep=1, **kw)
        return getattr(out, "cache", None) or getattr(out, "past_key_values", None), mask

    def _prefill_cached(self, reqs: list[PlannerRequest], rows: list[np.ndarray]) -> tuple[dict[str, Tensor], Any, Tensor]:
        """:meth:`_prefill` (right layout) with kept prompt prefixes (``cfg.prefix_cache_gib``), given the
        prompts' M-RoPE positions. A prompt whose prefix an earlier call kept prefills only its remainder, on
        top of that prefix; every other prompt prefills whole, as without the cache, and its prefix (its first
        slots: right padding starts every prompt at slot 0) is kept for later calls. So a call of new prompts
        costs one forward as before, a call of kept ones one shorter forward, and a mixed call one of each.
        Returns the inputs (each prompt's last token), the cache and its mask ``[U, W]`` of valid slots."""
        from robosteer.planners.hf_decode import _layer_kv
        from robosteer.planners.hf_prefix import KVLayers, prefix_end, prefix_key

        store = self._prefix_store()
        n_layers = len(self._decode_loop().layers)
        enc = [self._encode(r) for r in reqs]
        n = [len(e[0]) - 1 for e in enc]  # tokens to prefill, per prompt
        cut, keys = [], []
        for r, e, ni in zip(reqs, enc, n):
            nk = len(r.keyframes[-MAX_KEYFRAMES:])
            b = prefix_end(e[0], self.vision_start_id, nk, ni)
            k = prefix_key(e[0][:b], e[3][:nk], e[2][:nk]) if b else None
            cut.append(b if k is not None else 0)
            keys.append(k)
        got: dict[bytes, tuple] = {}
        todo: dict[bytes, int] = {}  # prefixes to keep after this call: key -> the first row that has it
        for i, k in enumerate(keys):
            if k is None or k in got or k in todo:
                continue
            hit = store.get(k)
            if hit is not None:
                got[k] = hit
                store.hits += 1
            else:
                todo[k] = i
        store.misses += len(todo)
        kept = [i for i, k in enumerate(keys) if k in got]
        whole = [i for i, k in enumerate(keys) if k not in got]
        store.tokens_reused += sum(cut[i] for i in kept)
        parts = []
        if whole:  # the prompts with no kept prefix: whole, in one forward with no past (plain right padding)
            cache, mask = self._segment_forward([enc[i] for i in whole], [rows[i] for i in whole], [0] * len(whole),
                                                [n[i] for i in whole])
            kv = [_layer_kv(cache, layer) for layer in range(n_layers)]
            at = {i: j for j, i in enumerate(whole)}
            for k, i in todo.items():
                j = at[i]
                store.put(k, [t[j, :, : cut[i]].clone() for t, _ in kv], [t[j, :, : cut[i]].clone() for _, t in kv])
            parts.append((whole, kv, mask))
            del cache
        if kept:  # the rest on top of their kept prefixes: the longest first, shorter ones then masked slack
            p = -(-max(cut[i] for i in kept) // 64) * 64
            ref = got[keys[kept[0]]][0][0]
            pk, pv = [], []
            for layer in range(n_layers):
                k_l = ref.new_zeros((len(kept), ref.shape[0], p, ref.shape[2]))
                v_l = ref.new_zeros((len(kept), ref.shape[0], p, ref.shape[2]))
                for j, i in enumerate(kept):
                    k_l[j, :, : cut[i]] = got[keys[i]][0][layer]
                    v_l[j, :, : cut[i]] = got[keys[i]][1][layer]
                pk.append(k_l), pv.append(v_l)
            cache, mask = self._segment_forward([enc[i] for i in kept], [rows[i] for i in kept],
                                                [cut[i] for i in kept], [n[i] for i in kept],
                                                (pk, pv, [cut[i] for i in kept]))
            parts.append((kept, [_layer_kv(cache, layer) for layer in range(n_layers)], mask))
            del cache
        last_ids = torch.tensor([[e[0][-1]] for e in enc], dtype=torch.long, device=self.device)
        if len(parts) == 1:  # one part holds every row, in order
            _, kv, mask = parts[0]
            return {"input_ids": last_ids}, KVLayers(kv), mask
        return {"input_ids": last_ids}, *KVLayers.merged(parts, len(reqs))

    @contextlib.contextmanager
    def _compiled_blocks(self):
        """Within: each repeated block (decoder layers, vision blocks) runs its ``torch.compile``d forward
        (``cfg.compile_blocks``; built once; shapes specialised, so a new batch or prompt length compiles
        again). Restored after, so the decode graph and the gradient passes keep the eager modules."""
        if self.cfg.compile_blocks == "none":
            yield
            return
        if getattr(self, "_compiled_pairs", None) is None:
            blocks = [b for n, m in self.model.named_modules() if isinstance(m, torch.nn.ModuleList)
                      and n.split(".")[-1] in ("layers", "blocks") and len(m) > 1 for b in m]
            self._compiled_pairs = _compile_forwards(blocks, self.cfg.compile_blocks, None)
        with _swapped_forwards(self._compiled_pairs):
            yield

    @contextlib.contextmanager
    def _compiled_decode(self):
        """Within (``cfg.compile_decode``): the language model's decoder layers run ``torch.compile``d forwards
        of their own (static shapes: one compilation per decode batch bucket and cache length), so the decode
        step's CUDA graph captures fused kernels instead of each layer's dozens of small ones."""
        if self.cfg.compile_decode == "none":
            yield
            return
        if getattr(self, "_decode_pairs", None) is None:
            layers = list(self.model.base_model.model.model.language_model.layers)
            self._decode_pairs = _compile_forwards(layers, self.cfg.compile_decode, False)
        with _swapped_forwards(self._decode_pairs):
            yield

    @contextlib.contextmanager
    def _rollout_adapter(self):
        """Within (``cfg.lora_rollout_dtype="model"``): every adapter weight reads a copy in the base weights'
        dtype, refreshed from the float32 weights on entry; the float32 tensors are put back on exit, so the
        optimizer and the gradient passes never see the copies. The copies are kept (same storage each call),
        so a decode graph captured over them stays valid."""
        if self.cfg.lora_rollout_dtype == "merged":
            with self._merged_adapter():
                yield
            return
        base_dt = next(q for n, q in self.model.named_parameters() if "lora_" not in n).dtype
        params = [q for n, q in self.model.named_parameters() if "lora_" in n and q.dtype != base_dt]
        if self.cfg.lora_rollout_dtype != "model" or not params:
            yield
            return
        saved = []
        try:
            with torch.no_grad():
                for q in params:
                    copy = getattr(q, "_rollout_copy", None)
                    if copy is None or copy.shape != q.shape or copy.device != q.device or copy.dtype != base_dt:
                        copy = q._rollout_copy = torch.empty(q.shape, dtype=base_dt, device=q.device)
                    copy.copy_(q.data)
                    saved.append((q, q.data))
                    q.data = copy
            yield
        finally:
            for q, data in saved:
                q.data = data

    @contextlib.contextmanager
    def _merged_adapter(self):
        """Within (``cfg.lora_rollout_dtype="merged"``): every adapted layer's base weight reads a merged copy
        ``W + sum_a s_a * B_a @ A_a`` (the active adapters; summed in float32, rounded once to the base dtype)
        and its adapter branch is off, so a forward costs what the base model's does. The copies are rebuilt
        from the current adapter on every entry (an optimizer step is seen at once) into the same storage (a
        decode graph captured over them stays valid); the base weights and adapter flags are put back on
        exit. Nothing is merged when the adapters are already off (the reference policy)."""
        layers = [m for m in self.model.modules() if hasattr(m, "lora_A") and hasattr(m, "base_layer")
                  and not getattr(m, "disable_adapters", False)
                  and any(a in m.lora_A for a in m.active_adapters)]
        saved = []
        try:
            with torch.no_grad():
                for m in layers:
                    w = m.base_layer.weight
                    buf = getattr(m, "_rollout_merged", None)
                    if buf is None or buf.shape != w.shape or buf.device != w.device or buf.dtype != w.dtype:
                        buf = m._rollout_merged = torch.empty_like(w.data)
                    acc = w.data.to(torch.float32, copy=True)  # .float() of a float32 weight is itself
                    for a in m.active_adapters:
                        if a in m.lora_A:
                            acc += m.get_delta_weight(a).float()
                    buf.copy_(acc)
                    del acc
                    saved.append((m, w, w.data, m._disable_adapters))
                    w.data = buf
                    # the flag itself: peft's enable_adapters(False) would also change requires_grad
                    m._disable_adapters = True
            yield
        finally:
            for m, w, data, flag in saved:
                w.data = data
                m._disable_adapters = flag

    def _shared_prefix(self, requests: list[PlannerRequest]) -> dict[str, Any] | None:
        """``generate`` inputs for a batch with repeated prompts: each distinct prompt but its last token is
        prefilled once, the KV cache (and M-RoPE offsets) copied to every request that shares it, and
        ``generate`` continues from there. None when every prompt is distinct."""
        index = self._distinct(requests, share=True)
        if len(set(index)) == len(requests):
            return None
        inputs, cache, _, last = self._prefill(requests, index)
        sel = torch.tensor(index, device=self.device)
        cache.reorder_cache(sel)
        # generate's later steps place tokens by the model's M-RoPE offsets (max position + 1 - length; the last
        # prompt token holds the max), which the prefill, given its positions, did not set
        deltas = last.to(self.device) + 1 - inputs["attention_mask"].sum(1)
        inner = self.model.base_model.model.model
        inner.rope_deltas = deltas[:, None].index_select(0, sel)
        ids, mask = inputs["input_ids"][sel], inputs["attention_mask"][sel]
        return {"input_ids": ids, "attention_mask": mask, self._cache_kwarg: cache}

    def _decode_loop(self) -> Any:
        """The CUDA-graph decode loop (built on first use)."""
        loop = getattr(self, "_loop", None)
        if loop is None:
            from robosteer.planners.hf_decode import DecodeLoop

            outer = self.model.base_model.model
            loop = self._loop = DecodeLoop(self.model, outer.model.language_model, outer.lm_head, use_graph=True)
            loop.step_context = self._compiled_decode
        return loop

    def _generate_graph(self, requests: list[PlannerRequest], sample: bool, pick: "_Pick") -> None:
        index = self._distinct(requests, share=self.cfg.share_prefix and sample)
        inputs, cache, prefix, last = self._prefill(requests, index, self.cfg.padding)
        sel = torch.tensor(index, device=self.device)
        positions = last.to(self.device)[sel]
        loop = self._decode_loop()
        loop.keep_bytes = int(self.cfg.decode_cache_gib * 2**30)
        loop.variant = (self.cfg.compile_decode,)  # a graph captured under one setting is not replayed under another
        loop.prepare(inputs["input_ids"][sel, -1], prefix[sel], cache, sel, positions, self.cfg.max_new_tokens)
        del cache
        loop.decode(pick.choose, self.eos_ids)

    @functools.cached_property
    def _cache_kwarg(self) -> str:
        """The name ``forward`` gives the KV cache: ``past_key_values`` (5.17) or ``cache`` (later 5.x)."""
        import inspect

        params = inspect.signature(self.model.base_model.model.forward).parameters
        return "cache" if "cache" in params else "past_key_values"

    def _request_key(self, r: PlannerRequest) -> tuple | None:
        """What a decision's prompt is made of (instruction and frame keys), or None if a frame has no key."""
        frames = list(r.keyframes[-MAX_KEYFRAMES:]) + list(r.window[-MAX_WINDOW:])
        keys = [self.frames.cached(f)[2] for f in frames]
        return None if any(k is None for k in keys) else (r.instruction, len(r.keyframes[-MAX_KEYFRAMES:]), tuple(keys))

    def _run_generate(self, requests: list[PlannerRequest], sample: bool, pick: "_Pick") -> None:
        """One decoding pass over ``requests``; ``pick`` collects the tokens and log-probabilities."""
        from transformers import LogitsProcessorList

        if self.cfg.decode == "graph" or (self.cfg.decode == "auto" and self.device.type == "cuda"):
            self._generate_graph(requests, sample, pick)
        else:
            shared = self._shared_prefix(requests) if self.cfg.share_prefix and sample else None
            inputs = self._batch(requests)[0] if shared is None else shared
            extra = {"cache_implementation": "static"} if (self.cfg.cache == "static" and shared is None) else {}
            self.model.generate(**inputs, logits_processor=LogitsProcessorList([pick]),
                                max_new_tokens=self.cfg.max_new_tokens, **extra)

    def _generate(self, requests: list[PlannerRequest], sample: bool, temperature: float,
                  seeds: list[int] | None) -> list[Completion]:
        pick = _Pick(sample, temperature, seeds if sample else None, self._gen, self.banned)
        was_training = self.model.training
        self.model.eval()
        if self.cfg.prefix_cache_gib > 0:  # what kept prefixes were computed with (outside the rollout copies)
            from robosteer.planners.hf_prefix import weights_ident

            self._ident_now = weights_ident(self.model) + (self.cfg.lora_rollout_dtype, self.cfg.compile_blocks)
        try:
            with self._rollout_adapter():
                self._run_generate(requests, sample, pick)
        finally:
            self.model.train(was_training)
        ids = torch.stack(pick.ids, 1).cpu().tolist() if pick.ids else [[] for _ in requests]
        lps = torch.stack(pick.lps, 1).cpu().tolist() if pick.lps else [[] for _ in requests]
        out = []
        eos = set(self.eos_ids)
        for t, lp in zip(ids, lps):
            n = next((k + 1 for k, tok in enumerate(t) if tok in eos), len(t))
            text = self.prefix_text + self.tokenizer.decode(t[:n], skip_special_tokens=True)
            out.append(Completion(text, t[:n], lp[:n]))
        return out

    def completion_ids(self, text: str) -> list[int]:
        """Token ids of a target text (teacher forcing), the chat turn's end token appended; with
        ``forced_prefix`` the prefix (part of the prompt then) is cut off."""
        ids = list(self.tokenizer(text, add_special_tokens=False)["input_ids"])
        k = len(self.prefix_ids)
        if k and ids[:k] == self.prefix_ids:
            ids = ids[k:]
        return ids + [self.end_id]

    def _teacher_forced(self, requests: list[PlannerRequest], seqs: list[list[int]]) -> tuple[Tensor, Tensor]:
        if len(requests) != len(seqs):
            raise ValueError(f"{len(requests)} requests but {len(seqs)} completions")
        t = max(1, max(len(s) for s in seqs))
        if torch.is_grad_enabled():  # learning: the decode buffers' memory is needed (and kept prefixes go stale)
            self.clear_caches(vision=False)
        comps = [list(s) if s else [self.end_id] for s in seqs]
        if self.cfg.padding == "right":
            logits = _ban(self._teacher_forced_right(requests, comps, t).float(), self.banned)
        else:
            inputs, p = self._batch(requests, comps)
            out = self.model(**inputs, logits_to_keep=t, use_cache=False)
            logits = _ban(out.logits.float(), self.banned)  # [B, t, V]: predictions at positions p-1 .. p+t-2
        cmask = torch.zeros((len(seqs), t), dtype=torch.float32)
        for i, s in enumerate(seqs):
            cmask[i, : len(s)] = 1.0
        return logits, cmask.to(logits.device)

    def _teacher_forced_right(self, requests: list[PlannerRequest], comps: list[list[int]], t: int) -> Tensor:
        """Logits ``[B, t, V]`` of each completion's tokens, every sequence (prompt, then its completion but the
        last token) from slot 0 with the padding after it, under causal attention alone (no mask: no token can
        see a pad). Positions from :meth:`_positions`, the completion continuing the prompt's last text
        position; the final norm's output is gathered at the predicting slots before ``lm_head``."""
        inputs, p = self._batch(requests)
        ids, mask, mm = inputs["input_ids"].cpu(), inputs["attention_mask"].cpu(), inputs["mm_token_type_ids"].cpu()
        b = len(requests)
        lengths = mask.sum(1).tolist()
        w = max(n + len(c) - 1 for n, c in zip(lengths, comps))
        ids_r = torch.full((b, w), self.pad_id, dtype=torch.long)
        mm_r = torch.zeros((b, w), dtype=torch.long)
        pos = np.zeros((3, b, w), np.int64)
        at = torch.zeros((b, t), dtype=torch.long)  # the slot predicting each completion token
        for i, (r, n, c) in enumerate(zip(requests, lengths, comps)):
            ids_r[i, :n] = ids[i, p - n :]
            mm_r[i, :n] = mm[i, p - n :]
            ids_r[i, n : n + len(c) - 1] = torch.tensor(c[:-1], dtype=torch.long)
            q = self._positions(r)
            pos[:, i, :n] = q
            pos[:, i, n : n + len(c) - 1] = int(q[0, -1]) + 1 + np.arange(len(c) - 1)
            at[i] = (n - 1 + torch.arange(t)).clamp(max=w - 1)
        dev = self.device
        outer = self.model.base_model.model
        out = outer.model(input_ids=ids_r.to(dev), attention_mask=None, mm_token_type_ids=mm_r.to(dev),
                          position_ids=torch.from_numpy(pos).to(dev), pixel_values=inputs["pixel_values"],
                          image_grid_thw=inputs["image_grid_thw"], use_cache=False)
        h = out.last_hidden_state
        h = h.gather(1, at.to(dev)[..., None].expand(-1, -1, h.shape[-1]))
        return outer.lm_head(h)

    def features(self, requests: list[PlannerRequest]) -> Tensor:
        """[B, hidden]: the last layer's hidden state at the last prompt token (what a value head reads)."""
        inputs, _ = self._batch(requests)
        out = self.model(**inputs, output_hidden_states=True, logits_to_keep=1, use_cache=False)
        return out.hidden_states[-1][:, -1].float()

    @property
    def feature_dim(self) -> int:
        cfg = self.model.base_model.model.config
        return int(getattr(cfg, "text_config", cfg).hidden_size)

    FREEZE_PARTS = ("none", "encoder")

    def freeze(self, part: str) -> "HFPlanner":
        """``encoder``: no LoRA update in the vision tower (already so with ``freeze_vision``); ``none``:
        nothing. Base weights are always frozen."""
        if part not in self.FREEZE_PARTS:
            raise RobosteerError(f"--freeze {part!r} is not available for the hf planner (none | encoder)")
        if part == "encoder":
            for n, q in self.model.named_parameters():
                if ".visual." in n:
                    q.requires_grad_(False)
        return self

    # ------------------------------------------------------------------ reference policy
    @contextlib.contextmanager
    def adapter(self, name: str | None) -> Iterator[None]:
        """Run under adapter ``name`` (None: the base model, adapter disabled); trainable flags restored."""
        if name is None:
            with self.model.disable_adapter():
                yield
            return
        flags = {n: q.requires_grad for n, q in self.model.named_parameters()}
        self.model.set_adapter(name)
        try:
            yield
        finally:
            self.model.set_adapter("default")
            for n, q in self.model.named_parameters():
                q.requires_grad_(flags[n])

    def reference_for(self, source: str | None) -> "_Reference":
        """The KL reference: ``source``'s adapter as a frozen second adapter, or the base model (adapter off)
        when ``source`` has none (training from the base). Shares every base weight with this planner."""
        d = Path(source[len("ckpt:"):] if source and source.startswith("ckpt:") else (source or ""))
        if source and (d / "adapter").is_dir():
            if "reference" not in self.model.peft_config:
                self.model.load_adapter(str(d / "adapter"), adapter_name="reference", is_trainable=False)
                self.model.set_adapter("default")
            return _Reference(self, "reference")
        return _Reference(self, None)

    def reference(self) -> "_Reference":
        """The base model (adapter disabled) as a reference."""
        return _Reference(self, None)

    # ------------------------------------------------------------------ checkpoints
    def save(self, directory: str | Path) -> Path:
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        self.model.save_pretrained(str(d / "adapter"), selected_adapters=["default"])
        write_planner_config(d, {"backend": "hf", "hf": asdict(self.cfg)})
        return d

    @classmethod
    def load(cls, directory: str | Path) -> "HFPlanner":
        d = Path(directory)
        cfg = HFConfig.from_dict(read_planner_config(d, "hf")["hf"])
        override = os.environ.get("ROBOSTEER_HF_MODEL")  # the base model moved (another machine)
        if override:
            cfg.model = override
        if not (d / "adapter").is_dir():
            raise ValueError(f"{d}: no adapter/ folder")
        return cls(cfg, adapter=d / "adapter")


class _Reference:
    """The KL reference of an :class:`HFPlanner`: its own weights under another adapter (or none)."""

    def __init__(self, planner: HFPlanner, adapter: str | None):
        self.planner, self.adapter_name = planner, adapter

    def to(self, device: Any) -> "_Reference":
        return self

    @torch.no_grad()
    def logprobs(self, requests: list[PlannerRequest], completions: list, temperature: float = 1.0) -> Tensor:
        with self.planner.adapter(self.adapter_name):
            return self.planner.logprobs(requests, completions, temperature)


__all__ = ["HFConfig", "HFPlanner", "FrameProcessor", "smart_resize"]
