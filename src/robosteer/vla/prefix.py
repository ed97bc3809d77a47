"""AttentionPrefix: learned keys and values prepended inside every decoder layer's attention of a frozen VLA.

"Lightweight Adaptation of Pretrained Robot Manipulation Systems", section 4.2.3, eq. 8:
``Attn_l(Q, K, V) = softmax(Q [K_phi_l; K]^T / sqrt(d_h)) [V_phi_l; V]`` with ``K_phi_l, V_phi_l`` of shape
``(n_kv, n_prefix, d_h)`` per layer (OpenVLA-7B: 32 layers x 2 x 32 x 16 x 128 = 4,194,304 parameters).

As the paper does, the prefix is injected by patching ``torch.nn.functional.scaled_dot_product_attention``
while a forward pre-hook on each decoder layer names the layer in a thread-local (never by replacing
``self_attn.forward``), so the model's own SDPA path, its KV cache and any device mapping stay as they are.
The prefix is not written into the KV cache: every call, prefill or decode step, sees it anew.

Initialisation: K from one activation capture (the keys the frozen model computes for the first ``n_prefix``
tokens of a sample prompt, per layer), V = 0. With V = 0 eq. 8 is *not* exactly the frozen model: the prefix
keys take a share ``alpha`` of each query's attention and give back zero, so every layer's attention output is
scaled by ``1 - alpha`` (the paper calls it transparent; a test measures the shift). ``gate=True`` makes the
module exactly transparent at initialisation: the output is ``O + g_l (O_eq8 - O)`` with a per-layer scalar
``g_l`` starting at 0 (the frozen output ``O`` costs a second attention call), so training first opens the
gate and the prefix then learns through it.
"""

from __future__ import annotations

import math
import threading
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from robosteer.errors import RobosteerError

_STATE = threading.local()  # .prefix (the AttentionPrefix of the running layer), .layer (its index)
_ORIGINAL_SDPA = F.scaled_dot_product_attention
_ATTACHED: list["AttentionPrefix"] = []


def _text_config(model: Any) -> Any:
    """The language model's config: ``config.text_config`` (an object or, in some VLAs, a dict) or ``config``."""
    cfg = getattr(model, "config", None)
    text = getattr(cfg, "text_config", None) or cfg
    if isinstance(text, dict):
        from types import SimpleNamespace

        text = SimpleNamespace(**text)
    return text


def _decoder_layers(model: Any) -> nn.ModuleList:
    """The language model's decoder layers: the ``ModuleList`` named ``layers`` with one entry per hidden layer."""
    n = getattr(_text_config(model), "num_hidden_layers", None)
    for name, m in model.named_modules():
        if isinstance(m, nn.ModuleList) and name.split(".")[-1] == "layers" and (n is None or len(m) == n):
            return m
    raise RobosteerError(f"{type(model).__name__}: no decoder layers found (a ModuleList named 'layers')")


def _shapes(model: Any) -> tuple[int, int, int]:
    """(layers, key/value heads, head dim) from a Hugging Face config."""
    cfg = _text_config(model)
    heads = cfg.num_attention_heads
    n_kv = getattr(cfg, "num_key_value_heads", None) or heads
    d_h = getattr(cfg, "head_dim", None) or cfg.hidden_size // heads
    return cfg.num_hidden_layers, n_kv, d_h


def _with_prefix(query: Tensor, key: Tensor, value: Tensor, attn_mask: Tensor | None, is_causal: bool,
                 kp: Tensor, vp: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``key``/``value`` ``[B, h, S, d]`` with the prefix ``[n_kv, P, d]`` in front (repeated to ``h`` heads when
    the model repeated its KV heads), and the mask that lets every query see every prefix slot."""
    b, h = key.shape[0], key.shape[1]
    if h != kp.shape[0]:
        if h % kp.shape[0]:
            raise RobosteerError(f"attention with {h} key heads cannot take a prefix of {kp.shape[0]}")
        kp, vp = (t.repeat_interleave(h // kp.shape[0], dim=0) for t in (kp, vp))
    p, q_len, s = kp.shape[1], query.shape[-2], key.shape[-2]
    key = torch.cat([kp.to(key.dtype)[None].expand(b, -1, -1, -1), key], 2)
    value = torch.cat([vp.to(value.dtype)[None].expand(b, -1, -1, -1), value], 2)
    if attn_mask is None:
        if is_causal:  # bottom-right aligned causal mask over the real keys, the prefix always visible
            i = torch.arange(q_len, device=key.device)[:, None] + (s - q_len)
            j = torch.arange(s, device=key.device)[None, :]
            attn_mask = torch.cat([torch.ones(q_len, p, dtype=torch.bool, device=key.device), j <= i], 1)
        return key, value, attn_mask
    pad_shape = attn_mask.shape[:-1] + (p,)
    pad = (torch.ones(pad_shape, dtype=torch.bool, device=attn_mask.device) if attn_mask.dtype == torch.bool
           else torch.zeros(pad_shape, dtype=attn_mask.dtype, device=attn_mask.device))
    return key, value, torch.cat([pad, attn_mask], -1)


def _patched_sdpa(query: Tensor, key: Tensor, value: Tensor, attn_mask: Tensor | None = None, dropout_p: float = 0.0,
                  is_causal: bool = False, scale: float | None = None, **kw: Any) -> Tensor:
    prefix, layer = getattr(_STATE, "prefix", None), getattr(_STATE, "layer", None)
    if prefix is None or layer is None:
        return _ORIGINAL_SDPA(query, key, value, attn_mask=attn_mask, dropout_p=dropout_p, is_causal=is_causal,
                              scale=scale, **kw)
    if prefix.capturing:
        prefix._capture(layer, key)
        return _ORIGINAL_SDPA(query, key, value, attn_mask=attn_mask, dropout_p=dropout_p, is_causal=is_causal,
                              scale=scale, **kw)
    k2, v2, m2 = _with_prefix(query, key, value, attn_mask, is_causal, prefix.k[layer], prefix.v[layer])
    out = _ORIGINAL_SDPA(query, k2, v2, attn_mask=m2, dropout_p=dropout_p, is_causal=False, scale=scale, **kw)
    if prefix.gate is None:
        return out
    frozen = _ORIGINAL_SDPA(query, key, value, attn_mask=attn_mask, dropout_p=dropout_p, is_causal=is_causal,
                            scale=scale, **kw)
    return frozen + prefix.gate[layer].to(out.dtype) * (out - frozen)


def attached_prefixes() -> tuple["AttentionPrefix", ...]:
    """The prefixes attached now, in attach order."""
    return tuple(_ATTACHED)


class AttentionPrefix(nn.Module):
    """``k``, ``v``: ``[n_layers, n_kv, n_prefix, d_h]``; ``gate`` (with ``gate=True``): ``[n_layers]``, zeros."""

    def __init__(self, n_layers: int, n_kv: int, n_prefix: int = 16, d_h: int = 128, gate: bool = False):
        super().__init__()
        if min(n_layers, n_kv, n_prefix, d_h) < 1:
            raise RobosteerError("an attention prefix needs n_layers, n_kv, n_prefix and d_h >= 1")
        self.shape = (int(n_layers), int(n_kv), int(n_prefix), int(d_h))
        self.k = nn.Parameter(torch.randn(*self.shape) / math.sqrt(d_h))  # replaced by init_keys' capture
        self.v = nn.Parameter(torch.zeros(*self.shape))
        self.gate = nn.Parameter(torch.zeros(n_layers)) if gate else None
        self.capturing = False
        self._captured: dict[int, Tensor] = {}
        self._handles: list[Any] = []

    @classmethod
    def for_model(cls, model: Any, n_prefix: int = 16, gate: bool = False) -> "AttentionPrefix":
        n_layers, n_kv, d_h = _shapes(model)
        return cls(n_layers, n_kv, n_prefix, d_h, gate)

    def parameter_count(self) -> int:
        """The prefix keys and values: ``n_layers * 2 * n_kv * n_prefix * d_h`` (the gate adds ``n_layers``)."""
        return self.k.numel() + self.v.numel()

    # ------------------------------------------------------------ attach / detach
    def attach(self, model: Any) -> "AttentionPrefix":
        """Freeze the model, hook its decoder layers and patch SDPA (once for every attached prefix)."""
        layers = _decoder_layers(model)
        n_layers, n_kv, d_h = _shapes(model)
        if (n_layers, n_kv, d_h) != (self.shape[0], self.shape[1], self.shape[3]):
            raise RobosteerError(f"prefix of shape {self.shape} for a model with {n_layers} layers, {n_kv} key/value "
                                 f"heads of {d_h}: the checkpoint was made for another model size")
        impl = getattr(model.config, "_attn_implementation", "sdpa")
        if impl not in ("sdpa", None):
            raise RobosteerError(f"the attention prefix patches SDPA; load the model with attn_implementation='sdpa' "
                                 f"(it uses {impl!r})")
        for p in model.parameters():
            p.requires_grad_(False)
        self.detach()
        for i, layer in enumerate(layers):
            self._handles.append(layer.register_forward_pre_hook(self._enter(i)))
            self._handles.append(layer.register_forward_hook(self._leave))
        if not _ATTACHED:
            F.scaled_dot_product_attention = _patched_sdpa
        _ATTACHED.append(self)
        return self

    def detach(self) -> None:
        """Remove the hooks; the last prefix to leave restores the original SDPA."""
        for h in self._handles:
            h.remove()
        self._handles = []
        if self in _ATTACHED:
            _ATTACHED.remove(self)
            if not _ATTACHED:
                F.scaled_dot_product_attention = _ORIGINAL_SDPA

    def _enter(self, i: int):
        def hook(module: nn.Module, args: Any) -> None:
            _STATE.prefix, _STATE.layer = self, i

        return hook

    def _leave(self, module: nn.Module, args: Any, out: Any) -> None:
        _STATE.prefix, _STATE.layer = None, None

    # ------------------------------------------------------------ initialisation
    def _capture(self, layer: int, key: Tensor) -> None:
        if layer not in self._captured:
            self._captured[layer] = key[0].detach()

    @torch.no_grad()
    def init_keys(self, model: Any, **inputs: Any) -> "AttentionPrefix":
        """K from one forward pass of the frozen model on ``inputs`` (a sample prompt): per layer, the keys of
        its first ``n_prefix`` tokens (repeated when the prompt is shorter); V stays zero."""
        self._captured = {}
        self.capturing = True
        try:
            model(**inputs)
        finally:
            self.capturing = False
        if len(self._captured) != self.shape[0]:
            raise RobosteerError(f"captured keys of {len(self._captured)} layers, expected {self.shape[0]}: attach "
                                 f"the prefix to this model first")
        n_kv, p = self.shape[1], self.shape[2]
        for layer, key in self._captured.items():  # key: [h, S, d]
            key = key[:: key.shape[0] // n_kv][:n_kv]  # repeated KV heads: one per group
            idx = torch.arange(p, device=key.device) % key.shape[1]
            self.k[layer].copy_(key[:, idx].to(self.k.dtype))
        self._captured = {}
        return self


__all__ = ["AttentionPrefix", "attached_prefixes"]
