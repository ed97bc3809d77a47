"""Real OpenVLA-style checkpoints from a local folder: they ship their own modeling code.

OpenVLA's Hugging Face release (``OpenVLAForActionPrediction``) is loaded through ``AutoModelForVision2Seq``
with ``trust_remote_code=True`` (its ``config.json`` maps the auto classes to ``modeling_prismatic.py`` in the
folder). The attention must be ``sdpa`` so that :class:`robosteer.vla.prefix.AttentionPrefix` reaches the
patched ``scaled_dot_product_attention``; flash attention would bypass it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from robosteer.errors import RobosteerError


def load_remote_model(path: str | Path, trust_remote_code: bool) -> Any:
    path = Path(path)
    cfg = json.loads((path / "config.json").read_text())
    if cfg.get("auto_map") and not trust_remote_code:
        raise RobosteerError(f"{path} ships its own modeling code ({', '.join(sorted(set(cfg['auto_map'].values())))});"
                             f" pass --trust-remote-code to run it")
    from transformers import AutoConfig, AutoModelForVision2Seq

    try:
        config = AutoConfig.from_pretrained(path, trust_remote_code=trust_remote_code)
        return AutoModelForVision2Seq.from_pretrained(path, config=config, trust_remote_code=trust_remote_code,
                                                      attn_implementation="sdpa").eval()
    except (OSError, ValueError) as e:
        raise RobosteerError(f"cannot load the VLA in {path}: {str(e).splitlines()[0]}") from None


__all__ = ["load_remote_model"]
