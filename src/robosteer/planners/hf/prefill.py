"""Prefill for the ``hf`` backend: M-RoPE positions once per prompt layout, the prompts' KV in either padding
layout, a sampled group's shared prompt prefilled once, and prompt prefixes kept across calls.

Kept prefixes (``HFConfig.prefix_cache_gib``): a MemER prompt is ``[system, task, keyframes..., "Recent frames:"
header][recent frames..., question]``. The first part changes only when the keyframe buffer does, so
consecutive decisions of an episode (and the members of a GRPO group) repeat it while the recent frames slide.
Its keys and values depend only on its tokens, frames and M-RoPE positions (causal attention, positions counted
from the prompt's start) and on the weights; :class:`PrefixStore` keeps them keyed by exactly that, and a later
call prefills only the rest of its prompt on top. Prompts with no kept prefix are prefilled whole (their
prefixes sliced out and kept); the others' remainders use their kept prefixes as the past (a padding mask hides
the slack between a short prefix and the longest one), and :class:`KVLayers` joins the two into one cache.
"""

from __future__ import annotations

import contextlib
import hashlib
from collections import OrderedDict
from typing import Any

import numpy as np
import torch
from torch import Tensor

from robosteer.errors import RobosteerError
from robosteer.hf_compat import output_cache
from robosteer.planners.base import PlannerRequest
from robosteer.planners.hf.compile import _compile_forwards, _swapped_forwards
from robosteer.planners.hf.config import MAX_KEYFRAMES, MAX_WINDOW
from robosteer.planners.hf.decode import _layer_kv, rope_positions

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


class PrefillMixin:
    """The prefill half of :class:`~robosteer.planners.hf.planner.HFPlanner`."""

    def _positions(self, r: PlannerRequest) -> np.ndarray:
        """``[3, L]`` M-RoPE positions of a request's prompt, from the model's own ``get_rope_index`` run once
        per prompt layout (instruction, frame counts and grids) on the CPU; a batch then needs
        no per-image loop on the GPU."""
        ids, _, grids, _ = self._encode(r)
        key = (r.instruction, len(r.keyframes[-MAX_KEYFRAMES:]), len(r.window[-MAX_WINDOW:]), tuple(grids))
        cache = self.__dict__.setdefault("_pos_cache", {})
        pos = cache.get(key)
        if pos is None:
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
        return inputs, output_cache(out), prefix, last

    def _prefix_store(self) -> Any:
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
        return output_cache(out), mask

    def _prefill_cached(self, reqs: list[PlannerRequest], rows: list[np.ndarray]) -> tuple[dict[str, Tensor], Any, Tensor]:
        """:meth:`_prefill` (right layout) with kept prompt prefixes (``cfg.prefix_cache_gib``), given the
        prompts' M-RoPE positions. A prompt whose prefix an earlier call kept prefills only its remainder, on
        top of that prefix; every other prompt prefills whole, as without the cache, and its prefix (its first
        slots: right padding starts every prompt at slot 0) is kept for later calls. So a call of new prompts
        costs one forward as before, a call of kept ones one shorter forward, and a mixed call one of each.
        Returns the inputs (each prompt's last token), the cache and its mask ``[U, W]`` of valid slots."""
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


__all__ = ["MIN_PREFIX", "KVLayers", "PrefillMixin", "PrefixStore", "prefix_end", "prefix_key", "weights_ident"]
