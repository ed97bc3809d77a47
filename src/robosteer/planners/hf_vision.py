"""One attention call per vision layer instead of one per frame (``HFConfig.vision_attention="batched"``).

Without flash-attention, transformers' Qwen2.5-VL / Qwen3-VL vision attention splits the packed patches of a
batch at ``cu_seqlens`` (a host sync per layer) and calls SDPA once per frame: 16 frames x 64 decisions x 24
layers = 24,576 small calls for one batch-64 prefill, most of the tower's time on the host. When every chunk
has the same length (frames of one size; Qwen2.5-VL's windows of an evenly divided frame) the chunks are just
a batch: this forward reshapes ``[chunks * n, heads, d]`` to ``[chunks, heads, n, d]`` and calls SDPA once. The
projections and the rotary embedding are the module's own; chunks of unequal length, a flash-attention config
or an unknown signature go to the original forward. A test compares the tower's outputs with the original.
"""

from __future__ import annotations

import contextlib
import sys
import types
from typing import Any, Iterator

import torch
import torch.nn.functional as F
from torch import Tensor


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


__all__ = ["batch_vision_attention", "original_vision_attention"]
