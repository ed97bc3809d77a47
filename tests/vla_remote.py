"""A policy folder turned into a checkpoint that ships its own modeling code (its own config class and
model_type, an ``auto_map``): what a real OpenVLA-style folder looks like to the loader. Shared by the VLA tests."""

from __future__ import annotations

import json
from pathlib import Path

REMOTE_MODELING = '''
from robosteer.vla.policy import tiny_classes

_Config, _Model = tiny_classes()


class RemoteVLAConfig(_Config):
    model_type = "remote-test-vla"


class RemoteVLAForActionPrediction(_Model):
    config_class = RemoteVLAConfig
'''


def make_remote(folder: Path) -> Path:
    """Rewrite the saved policy in ``folder`` (in place) as a remote-code checkpoint; returns ``folder``."""
    (folder / "modeling_remote.py").write_text(REMOTE_MODELING)
    cfg = json.loads((folder / "config.json").read_text())
    cfg.update(model_type="remote-test-vla", architectures=["RemoteVLAForActionPrediction"],
               auto_map={"AutoConfig": "modeling_remote.RemoteVLAConfig",
                         "AutoModelForVision2Seq": "modeling_remote.RemoteVLAForActionPrediction"})
    (folder / "config.json").write_text(json.dumps(cfg))
    return folder
