"""A cache of prompt-prefix KV across ``generate`` calls for the ``hf`` backend (``HFConfig.prefix_cache_gib``).

A MemER prompt is ``[system, task, keyframes..., "Recent frames:" header][recent frames..., question]``. The
first part changes only when the keyframe buffer does, so consecutive decisions of an episode (and the
members of a GRPO group, which start from one seed) repeat it call after call while the recent frames slide.
Its keys and values depend only on its own tokens, frames and M-RoPE positions (causal attention, positions
counted from the prompt's start) and on the weights; this module keeps them, keyed by exactly that, so a later
call prefills only the rest of its prompt on top of the kept prefix:

* :func:`prefix_end`: where a request's cacheable prefix ends (the first recent frame's vision-start token);
* :class:`PrefixStore`: the kept prefixes, least recently used dropped first beyond a byte budget, and
  dropped all at once when the weights they were computed with change (:meth:`PrefixStore.check`).

The planner's ``_prefill_cached`` (``planners/hf.py``) prefills the prompts with no kept prefix whole (their
prefixes are then sliced out and kept) and the others' remainders with their kept prefixes as the past (a
padding mask hides the slack between a short prefix and the longest one); :class:`KVLayers` joins the two
into one cache, which the decode loop reads as it reads any other.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from typing import Any

import numpy as np
import torch
from torch import Tensor

MIN_PREFIX = 16  # shorter prefixes are not worth a cache entry


def prefix_end(ids: list[int], vision_start_id: int, n_keyframes: int, n_prefill: int) -> int:
    """The length of a prompt's cacheable prefix: everything before the first recent frame (the
    ``n_keyframes + 1``-th vision-start token); 0 when the prompt has no recent frame, when that prefix is
    shorter than :data:`MIN_PREFIX` or when it is not shorter than the ``n_prefill`` tokens to prefill."""
    at = np.flatnonzero(np.asarray(ids) == vision_start_id)
    if len(at) <= n_keyframes:
        return 0
    t = int(at[n_keyframes])
    return t if MIN_PREFIX <= t < n_prefill else 0


def prefix_key(ids: list[int], frame_keys: list[Any], grids: list[tuple[int, int, int]]) -> bytes | None:
    """What a prefix's KV depends on besides the weights: its token ids, its frames (by content key) and
    their grids (the M-RoPE positions of its image tokens). None when a frame has no key."""
    if any(k is None for k in frame_keys):
        return None
    h = hashlib.blake2b(np.asarray(ids, dtype=np.int64).tobytes(), digest_size=20)
    h.update(repr((list(frame_keys), list(grids))).encode())
    return h.digest()


def weights_ident(model: Any) -> tuple:
    """Changes whenever a parameter is updated in place by autograd-visible ops (optimizer steps,
    ``load_state_dict``), moved or swapped, and with the active adapter and its on/off state. Writes through
    ``.data`` are invisible to it (as to autograd): call ``HFPlanner.clear_caches()`` after such edits."""
    params = list(model.parameters())
    lora = [m for m in model.modules() if hasattr(m, "lora_A")]
    return (sum(p._version for p in params), tuple(p.data_ptr() for p in params[:2]), str(params[0].device),
            tuple(sorted(getattr(model, "active_adapters", None) or [])),
            any(getattr(m, "disable_adapters", False) for m in lora))


class KVLayers:
    """A prefilled cache as the decode loop reads it (``layers[i].keys`` / ``.values``, ``[U, kv_heads, W, d]``),
    without transformers' ``DynamicCache`` (whose first ``update`` copies what it is given)."""

    class _Layer:
        __slots__ = ("keys", "values")

        def __init__(self, keys: Tensor, values: Tensor):
            self.keys, self.values = keys, values

    def __init__(self, kv: list[tuple[Tensor, Tensor]]):
        self.layers = [KVLayers._Layer(k, v) for k, v in kv]

    @staticmethod
    def merged(parts: list[tuple[list[int], list[tuple[Tensor, Tensor]], Tensor]], u: int) -> tuple["KVLayers", Tensor]:
        """One cache of ``u`` rows from parts ``(rows, per-layer (keys, values), mask [len(rows), W_part])``, each
        part's slots at the start of its rows and zeros (masked) after; returns it and its ``[u, W]`` mask. Each
        part's layer is released once copied, so the parts and the whole are not all held at once."""
        w = max(m.shape[1] for _, _, m in parts)
        device = parts[0][2].device
        index = [torch.tensor(rows, device=device) for rows, _, _ in parts]  # once, not per layer
        mask = torch.zeros((u, w), dtype=torch.long, device=device)
        for idx, (_, _, m) in zip(index, parts):
            mask[idx, : m.shape[1]] = m
        out = []
        for layer in range(len(parts[0][1])):
            k0 = parts[0][1][layer][0]
            k = k0.new_zeros((u, k0.shape[1], w, k0.shape[3]))
            v = torch.zeros_like(k)
            for idx, (_, kv, m) in zip(index, parts):
                pk, pv = kv[layer]
                kv[layer] = None
                k[idx, :, : m.shape[1]] = pk
                v[idx, :, : m.shape[1]] = pv
                del pk, pv
            out.append((k, v))
        return KVLayers(out), mask


class PrefixStore:
    """Kept prompt prefixes: ``key -> (keys, values)``, each a list over layers of ``[kv_heads, n, head_dim]``
    tensors; least recently used dropped first beyond ``max_bytes``; all dropped when :meth:`check` sees a
    different identity (weights, adapter state, or a setting that changes the kernels)."""

    def __init__(self, max_bytes: int):
        self.max_bytes = max_bytes
        self.entries: "OrderedDict[bytes, tuple[list[Tensor], list[Tensor], int]]" = OrderedDict()
        self.ident: tuple | None = None
        self.hits = self.misses = self.tokens_reused = 0

    def check(self, ident: tuple) -> None:
        if ident != self.ident:
            self.entries.clear()
            self.ident = ident

    def get(self, key: bytes) -> tuple[list[Tensor], list[Tensor], int] | None:
        got = self.entries.get(key)
        if got is not None:
            self.entries.move_to_end(key)
        return got

    def put(self, key: bytes, keys: list[Tensor], values: list[Tensor]) -> None:
        size = sum(t.numel() * t.element_size() for t in keys + values)
        if size > self.max_bytes:
            return
        self.entries[key] = (keys, values, size)
        self.entries.move_to_end(key)
        total = sum(e[2] for e in self.entries.values())
        while total > self.max_bytes:
            _, (_, _, s) = self.entries.popitem(last=False)
            total -= s

    def clear(self) -> None:
        self.entries.clear()

    @property
    def bytes(self) -> int:
        return sum(e[2] for e in self.entries.values())


__all__ = ["MIN_PREFIX", "KVLayers", "PrefixStore", "prefix_end", "prefix_key", "weights_ident"]
