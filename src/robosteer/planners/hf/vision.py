"""Frames for the ``hf`` backend: the Qwen-VL patchifier in NumPy (no torchvision), the visual-embedding cache
keyed by frame content, and one attention call per vision layer instead of one per frame.

Batched vision attention (``HFConfig.vision_attention="batched"``): without flash-attention, transformers' Qwen
vision attention splits the packed patches of a batch at ``cu_seqlens`` (a host sync per layer) and calls SDPA
once per frame: 16 frames x 64 decisions x 24 layers = 24,576 small calls for one batch-64 prefill. When every
chunk has the same length the chunks are a batch: ``[chunks * n, heads, d]`` is reshaped to
``[chunks, heads, n, d]`` and SDPA is called once. Chunks of unequal length, a flash-attention config or an
unknown signature go to the original forward. Tests compare the arrays with transformers' image processor and
the tower's outputs with the original attention.
"""

from __future__ import annotations

import contextlib
import hashlib
import math
import sys
import types
from collections import OrderedDict
from typing import Any, Iterator

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from robosteer.planners.hf.config import CLIP_MEAN, CLIP_STD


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


# ---------------------------------------------------------------- batched vision attention


def _batched_forward(self: Any, hidden_states: Tensor, cu_seqlens: Tensor,
                     position_embeddings: tuple[Tensor, Tensor] | None = None, **kwargs: Any) -> Tensor:
    orig = self._robosteer_orig_forward
    if position_embeddings is None or "flash" in str(getattr(self.config, "_attn_implementation", "")):
        return orig(hidden_states, cu_seqlens, position_embeddings=position_embeddings, **kwargs)
    seq = hidden_states.shape[0]
    last = self._robosteer_last  # shared by the tower's layers, which all get the same cu_seqlens tensor
    if last and last[0] is cu_seqlens:  # checked once per tower forward (a host sync), not once per layer
        n = last[1]
    else:
        lengths = (cu_seqlens[1:] - cu_seqlens[:-1]).tolist()
        n = lengths[0] if lengths and all(x == lengths[0] for x in lengths) and lengths[0] * len(lengths) == seq else 0
        last[:] = [cu_seqlens, n]
    if not n:
        return orig(hidden_states, cu_seqlens, position_embeddings=position_embeddings, **kwargs)
    q, k, v = self.qkv(hidden_states).reshape(seq, 3, self.num_heads, -1).permute(1, 0, 2, 3).unbind(0)
    cos, sin = position_embeddings
    q, k = self._robosteer_rope(q, k, cos, sin)  # [seq, heads, d]
    c = seq // n
    q, k, v = (t.reshape(c, n, self.num_heads, -1).transpose(1, 2) for t in (q, k, v))
    out = F.scaled_dot_product_attention(q, k, v, scale=self.scaling)  # [c, heads, n, d]
    return self.proj(out.transpose(1, 2).reshape(seq, -1))


def batch_vision_attention(tower: Any) -> int:
    """Give every vision attention module of ``tower`` the batched forward; returns how many were patched."""
    count, last = 0, []
    for mod in tower.modules():
        if type(mod).__name__.endswith("VisionAttention") and hasattr(mod, "qkv") and hasattr(mod, "proj"):
            rope = getattr(sys.modules[type(mod).__module__], "apply_rotary_pos_emb_vision", None)
            if rope is None or "_robosteer_orig_forward" in mod.__dict__:
                continue
            mod._robosteer_orig_forward = mod.forward
            mod._robosteer_rope = rope
            mod._robosteer_last = last
            mod.forward = types.MethodType(_batched_forward, mod)
            count += 1
    return count


@contextlib.contextmanager
def original_vision_attention(tower: Any) -> Iterator[None]:
    """Run ``tower`` with transformers' own per-frame loop for a while (benchmarks' plain-HF baseline)."""
    mods = [m for m in tower.modules() if "_robosteer_orig_forward" in m.__dict__]
    for m in mods:
        m.forward = m._robosteer_orig_forward
    try:
        yield
    finally:
        for m in mods:
            m.forward = types.MethodType(_batched_forward, m)


__all__ = ["FrameProcessor", "VisionCache", "batch_vision_attention", "original_vision_attention", "smart_resize"]
