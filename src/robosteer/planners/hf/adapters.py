"""LoRA for the ``hf`` backend: which projections it adapts, the adapter views used for sampling (a copy in the
base weights' dtype, or merged weights), freezing, and the KL reference as a second adapter on the same
weights."""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Any, Iterator

import torch
from torch import Tensor

from robosteer.errors import RobosteerError
from robosteer.planners.base import PlannerRequest


class AdapterMixin:
    """The adapter half of :class:`~robosteer.planners.hf.planner.HFPlanner`."""

    def _target_regex(self) -> str:
        names = "|".join(sorted(set(self.cfg.target_modules)))
        rx = rf".*language_model\..*\.({names})"
        if not self.cfg.freeze_vision:
            rx += r"|.*visual\.blocks\..*\.attn\.(qkv|proj)"
        return rx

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

    def reference_for(self, source: str | None, device: Any = None) -> "_Reference":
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

    FREEZE_PARTS = ("none", "encoder")

    def freeze(self, part: str) -> Any:
        """``encoder``: no LoRA update in the vision tower (already so with ``freeze_vision``); ``none``:
        nothing. Base weights are always frozen."""
        if part not in self.FREEZE_PARTS:
            raise RobosteerError(f"--freeze {part!r} is not available for the hf planner (none | encoder)")
        if part == "encoder":
            for n, q in self.model.named_parameters():
                if ".visual." in n:
                    q.requires_grad_(False)
        return self


class _Reference:
    """The KL reference of an :class:`HFPlanner`: its own weights under another adapter (or none)."""

    def __init__(self, planner: Any, adapter: str | None):
        self.planner, self.adapter_name = planner, adapter

    def to(self, device: Any) -> "_Reference":
        return self

    @torch.no_grad()
    def logprobs(self, requests: list[PlannerRequest], completions: list, temperature: float = 1.0) -> Tensor:
        with self.planner.adapter(self.adapter_name):
            return self.planner.logprobs(requests, completions, temperature)


__all__ = ["AdapterMixin"]
