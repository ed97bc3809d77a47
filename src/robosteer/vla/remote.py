"""Real OpenVLA-style checkpoints from a local folder: they ship their own modeling code.

OpenVLA's Hugging Face release (``OpenVLAForActionPrediction``) maps ``AutoModelForVision2Seq`` to
``modeling_prismatic.py`` in its folder (``config.json``'s ``auto_map``); the class is read from that file,
which runs the folder's code and so needs ``trust_remote_code``. The attention must be ``sdpa`` so that :class:`robosteer.vla.prefix.AttentionPrefix` reaches the
patched ``scaled_dot_product_attention``; flash attention would bypass it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from robosteer.errors import RobosteerError


MODEL_KEYS = ("AutoModelForVision2Seq", "AutoModelForImageTextToText", "AutoModelForCausalLM")


def load_remote_model(path: str | Path, trust_remote_code: bool) -> Any:
    """The model class the folder's ``config.json`` ``auto_map`` names (OpenVLA: ``AutoModelForVision2Seq`` ->
    ``modeling_prismatic.OpenVLAForActionPrediction``), from the folder's own code, with SDPA attention."""
    path = Path(path)
    cfg = json.loads((path / "config.json").read_text())
    auto = cfg.get("auto_map") or {}
    ref = next((auto[k] for k in MODEL_KEYS if k in auto), None)
    if ref is None:
        raise RobosteerError(f"{path}: config.json names no model class for a VLA (auto_map needs one of "
                             f"{', '.join(MODEL_KEYS)}); is this an OpenVLA-style checkpoint?")
    if not trust_remote_code:
        raise RobosteerError(f"{path} ships its own modeling code ({ref}); pass --trust-remote-code to run it")
    from transformers.dynamic_module_utils import get_class_from_dynamic_module

    try:
        cls = get_class_from_dynamic_module(ref, str(path))
        return cls.from_pretrained(path, attn_implementation="sdpa").eval()
    except (OSError, ValueError, ImportError) as e:
        raise RobosteerError(f"cannot load the VLA in {path}: {str(e).splitlines()[0]}") from None


def load_part(auto_cls: Any, what: str, path: str | Path, trust_remote_code: bool) -> Any:
    """A folder's tokenizer or image processor through ``auto_cls.from_pretrained``, always told
    ``trust_remote_code`` (transformers would otherwise ask on standard input); any failure in one line."""
    try:
        return auto_cls.from_pretrained(str(path), trust_remote_code=trust_remote_code)
    except ValueError as e:
        if "trust_remote_code" in str(e):
            raise RobosteerError(f"{path}: its {what} is the folder's own code; pass --trust-remote-code to run "
                                 "it") from None
        raise RobosteerError(f"cannot load the {what} in {path}: {_first_line(e)}") from None
    except Exception as e:  # the folder's code may fail in any way (a missing import, a bad field)
        raise RobosteerError(f"cannot load the {what} in {path}: {type(e).__name__}: {_first_line(e)}") from None


def load_image_processor(path: str | Path, trust_remote_code: bool) -> Any:
    """The folder's own image processor (``preprocessor_config.json``; OpenVLA's ``PrismaticImageProcessor``:
    224 px, its own normalisation), through ``AutoImageProcessor``."""
    from transformers import AutoImageProcessor

    return load_part(AutoImageProcessor, "image processor", path, trust_remote_code)


def _first_line(e: BaseException) -> str:
    return (str(e).strip().splitlines() or [type(e).__name__])[0][:300]


__all__ = ["load_image_processor", "load_part", "load_remote_model"]
