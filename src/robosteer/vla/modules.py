"""Steering modules as files: a folder with ``module.json`` (kind and shape) and ``module.safetensors``.

``kind`` is ``soft_prompt`` (:class:`~robosteer.vla.soft_prompt.SoftPromptModule`) or ``prefix``
(:class:`~robosteer.vla.prefix.AttentionPrefix`). Loading one onto a policy of another size fails with one line.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from robosteer.errors import RobosteerError
from robosteer.vla.prefix import AttentionPrefix
from robosteer.vla.soft_prompt import SoftPromptModule

KINDS = ("soft_prompt", "prefix")


def make_module(kind: str, policy: Any, k: int = 16, mode: str = "add", gate: bool = True) -> Any:
    """A fresh module for ``policy``'s model (``k``: soft-prompt vectors or prefix slots), on the policy's device,
    attached. A prefix's keys come from one activation capture on a sample prompt of the goal suite."""
    if kind == "soft_prompt":
        dim = policy.model.get_input_embeddings().embedding_dim
        return attach(SoftPromptModule(k, dim, mode).to(policy.device), policy)
    if kind == "prefix":
        pre = AttentionPrefix.for_model(policy.model, k, gate=gate).to(policy.device).attach(policy.model)
        import numpy as np

        frames = np.zeros((1, policy.image_size, policy.image_size, 3), np.uint8) + 128
        b = policy.encode(frames, ["put the red cube in the bin"])
        pre.init_keys(policy.model, input_ids=b.input_ids, attention_mask=b.attention_mask,
                      pixel_values=b.pixel_values)
        return pre
    from robosteer.registry import did_you_mean

    raise RobosteerError(f"unknown steering module {kind!r}{did_you_mean(kind, list(KINDS))}")


def attach(module: Any, policy: Any) -> Any:
    """Attach ``module`` to ``policy``'s model (a soft prompt learns where the prompt starts and ends)."""
    if isinstance(module, SoftPromptModule):
        return module.attach(policy.model, policy.bos_id, policy.pad_id, policy.actions.first_id)
    return module.attach(policy.model)


def module_kind(module: Any) -> str:
    return "soft_prompt" if isinstance(module, SoftPromptModule) else "prefix"


def save_module(module: Any, path: str | Path) -> Path:
    from safetensors.torch import save_file

    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    kind = module_kind(module)
    meta = ({"kind": kind, "k": module.k, "dim": module.dim, "mode": module.mode} if kind == "soft_prompt" else
            {"kind": kind, "shape": list(module.shape), "gate": module.gate is not None})
    save_file({n: p.detach().contiguous().cpu() for n, p in module.named_parameters()}, str(path / "module.safetensors"))
    (path / "module.json").write_text(json.dumps(meta, indent=2) + "\n")
    return path


def load_module(path: str | Path, policy: Any) -> Any:
    """Read a module folder and attach it to ``policy`` (one clear line if it was made for another model)."""
    from safetensors.torch import load_file

    path = Path(path)
    if not (path / "module.json").is_file():
        raise RobosteerError(f"{path} is not a steering-module folder (no module.json); train one with `robosteer vla "
                             f"train`")
    meta = json.loads((path / "module.json").read_text())
    if meta.get("kind") == "soft_prompt":
        mod = SoftPromptModule(int(meta["k"]), int(meta["dim"]), meta.get("mode", "add")).to(policy.device)
        attach(mod, policy)
    elif meta.get("kind") == "prefix":
        n_layers, n_kv, n_prefix, d_h = (int(x) for x in meta["shape"])
        mod = AttentionPrefix(n_layers, n_kv, n_prefix, d_h, gate=bool(meta.get("gate"))).to(policy.device)
        mod.attach(policy.model)
    else:
        raise RobosteerError(f"{path / 'module.json'}: unknown kind {meta.get('kind')!r} (soft_prompt or prefix)")
    state = load_file(str(path / "module.safetensors"))
    with torch.no_grad():
        for n, p in mod.named_parameters():
            p.copy_(state[n].to(p.dtype))
    return mod


__all__ = ["KINDS", "attach", "load_module", "make_module", "module_kind", "save_module"]
