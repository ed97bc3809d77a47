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


TINY_PROCESSOR = '''
import numpy as np
import torch
from transformers.image_processing_utils import BaseImageProcessor, BatchFeature


class TinyImageProcessor(BaseImageProcessor):
    model_input_names = ["pixel_values"]

    def __init__(self, size=64, mean=0.25, std=0.5, **kwargs):
        super().__init__(**kwargs)
        self.size, self.mean, self.std = size, mean, std

    def preprocess(self, images, return_tensors=None, **kwargs):
        x = torch.from_numpy(np.stack([np.asarray(i) for i in images])).permute(0, 3, 1, 2).float() / 255.0
        x = torch.nn.functional.interpolate(x, size=(self.size, self.size), mode="area")
        return BatchFeature({"pixel_values": (x - self.mean) / self.std}, tensor_type=return_tensors)
'''


def with_processor(folder: Path, code: str = TINY_PROCESSOR, size: int = 64) -> Path:
    """Give the checkpoint in ``folder`` its own image processor (remote code: an area resize to ``size`` px and a
    normalisation with mean 0.25, std 0.5); returns ``folder``."""
    (folder / "processing_tiny.py").write_text(code)
    (folder / "preprocessor_config.json").write_text(json.dumps({
        "image_processor_type": "TinyImageProcessor", "size": size, "mean": 0.25, "std": 0.5,
        "auto_map": {"AutoImageProcessor": "processing_tiny.TinyImageProcessor"}}))
    return folder
