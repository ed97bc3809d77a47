"""The video-diffusion planner (AVDC-style): future frames from the current frame and the task's text.

``VideoPlanner`` predicts v for ``frames`` future frames given the noisy video, the timestep and a
:class:`~robosteer.diffusion.samplers.Cond`:

* the network is diffusers' ``UNet2DModel`` with the predicted frames stacked on channels and the condition
  frame concatenated to them (AVDC concatenates its condition frame on channels too), attention only at the
  coarsest level. Why not a 3-D UNet: on this project's CPU target it costs 7-20x more per forward at 32 px,
  and a 7-frame clip of a flat scene fits in the channels of a 2-D UNet (docs/design.md, "Video-diffusion
  planner");
* the condition tokens (the instruction's embedding, and a goal image's embedding when a sampler appends it)
  are attention-pooled by a learned query and added to the time embedding through the UNet's
  ``class_embed_type="identity"`` slot, as AVDC adds its pooled text;
* ``drop`` replaces the tokens by a learned null token and the condition frame by zeros: the unconditional
  prediction that condition dropout trains, for classifier-free guidance;
* ``residual`` (the default): the network sees and predicts the video *relative to its condition frame*, so a
  still scene is the zero video and only what moves has to be learned. The samplers and the loss stay in
  pixel space: with ``x0 = frame + r``, the noisy residual is ``x_t - sqrt(abar_t) frame`` (the same noise)
  and ``v = v_r - sqrt(1 - abar_t) frame`` exactly. A small model trained for minutes on a CPU otherwise does
  worse on held-out clips than copying the condition frame (measured: x0 error 0.036 against 0.005 at
  mid-range noise after 600 steps).

A model folder holds ``config.json`` (the :class:`VideoSpec`) and ``model.safetensors`` (everything but a CLIP
goal encoder, which is loaded from its own folder).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from robosteer.diffusion.encoders import TextEncoder, image_encoder, to_unit, vocabulary
from robosteer.diffusion.samplers import Cond
from robosteer.errors import RobosteerError

MODEL_FILE, CONFIG_FILE = "model.safetensors", "config.json"


@dataclass
class VideoSpec:
    env: str = "memtable"  # memtable | metaworld: where the training videos came from
    tasks: list[str] = field(default_factory=list)  # task names the model was trained on
    instructions: list[str] = field(default_factory=list)  # their instructions (same order)
    frames: int = 7  # predicted frames after the condition frame (AVDC: 7)
    size: int = 32  # frame height and width
    channels: tuple[int, ...] = (32, 64, 64)  # UNet block widths; attention only in the last
    layers_per_block: int = 1
    embed_dim: int = 64  # condition-token width (a CLIP goal encoder sets its own: 512 for ViT-B/32)
    goal_encoder: str = "embedded"  # embedded | clip:PATH
    train_steps: int = 100  # diffusion steps of the schedule
    cameras: list[str] = field(default_factory=list)  # metaworld: the cameras of the training videos
    residual: bool = True  # predict the video relative to the condition frame (see the module docstring)

    def __post_init__(self) -> None:
        self.channels = tuple(int(c) for c in self.channels)
        if self.size % (2 ** (len(self.channels) - 1)):
            raise RobosteerError(f"frame size {self.size} must be divisible by {2 ** (len(self.channels) - 1)} "
                                 f"for {len(self.channels)} UNet levels")


class VideoPlanner(nn.Module):
    def __init__(self, spec: VideoSpec):
        super().__init__()
        from diffusers import UNet2DModel

        self.spec = spec
        self.image = image_encoder(spec.goal_encoder, spec.size, spec.embed_dim)
        if getattr(self.image, "kind", "") == "clip":
            spec.embed_dim = self.image.dim
        d = spec.embed_dim
        self.text = TextEncoder(vocabulary(spec.instructions), d)
        n = len(spec.channels)
        down = ["DownBlock2D"] * (n - 1) + ["AttnDownBlock2D"]
        up = ["AttnUpBlock2D"] + ["UpBlock2D"] * (n - 1)
        self.unet = UNet2DModel(sample_size=spec.size, in_channels=3 * spec.frames + 3, out_channels=3 * spec.frames,
                                block_out_channels=spec.channels, layers_per_block=spec.layers_per_block,
                                down_block_types=tuple(down), up_block_types=tuple(up), class_embed_type="identity",
                                attention_head_dim=8, norm_num_groups=8)
        temb = spec.channels[0] * 4
        self.null = nn.Parameter(torch.zeros(d))
        self.query = nn.Parameter(torch.randn(d) / d ** 0.5)
        self.key = nn.Linear(d, d)
        self.value = nn.Linear(d, d)
        self.cond_mlp = nn.Sequential(nn.Linear(d, temb), nn.SiLU(), nn.Linear(temb, temb))
        self.logit_scale = nn.Parameter(torch.tensor(float(np.log(1 / 0.07))))  # CLIP's initial temperature
        from robosteer.diffusion.schedule import make_scheduler

        abar = make_scheduler(spec.train_steps).alphas_cumprod.float()
        self.register_buffer("abar", abar, persistent=False)

    # ---------------------------------------------------------------------------------- conditions
    def text_tokens(self, instructions: list[str]) -> torch.Tensor:
        """``[B, 1, D]``: one token per instruction."""
        return self.text(instructions)[:, None]

    def goal_embedding(self, goals: "np.ndarray | torch.Tensor") -> torch.Tensor:
        """``[B, D]`` from uint8 goal images ``[B, H, W, 3]``."""
        return self.image(goals)

    def condition(self, instructions: list[str], frames: "np.ndarray | torch.Tensor") -> Cond:
        """The forward condition of a batch: uint8 condition frames ``[B, H, W, 3]`` and the instructions."""
        tokens = self.text_tokens(instructions)
        frame = self.check_frames(frames).to(tokens.device)
        return Cond(frame, tokens, torch.ones(tokens.shape[:2], dtype=torch.bool, device=tokens.device))

    def check_frames(self, frames: "np.ndarray | torch.Tensor") -> torch.Tensor:
        x = to_unit(frames)
        if tuple(x.shape[-2:]) != (self.spec.size, self.spec.size):
            raise RobosteerError(f"frames are {x.shape[-2]}x{x.shape[-1]}, the video model was trained on "
                                 f"{self.spec.size}x{self.spec.size}")
        return x

    def pool(self, cond: Cond) -> torch.Tensor:
        tokens = cond.tokens
        mask, drop = cond.mask.to(tokens.device), cond.drop.to(tokens.device)
        if bool(drop.any()):
            null = self.null.expand(tokens.shape[0], 1, -1)
            tokens = torch.where(drop[:, None, None], torch.nn.functional.pad(null, (0, 0, 0, tokens.shape[1] - 1)),
                                 tokens)
            first = torch.zeros_like(mask)
            first[:, 0] = True
            mask = torch.where(drop[:, None], first, mask)
        scores = (self.key(tokens) @ self.query) / tokens.shape[-1] ** 0.5
        scores = scores.masked_fill(~mask, float("-inf"))
        w = torch.softmax(scores, dim=1)
        return (w[..., None] * self.value(tokens)).sum(1)

    # ---------------------------------------------------------------------------------- the network
    def forward(self, x_t: torch.Tensor, t: "int | torch.Tensor", cond: Cond) -> torch.Tensor:
        """v-prediction ``[B, F, 3, S, S]`` for noisy videos ``x_t`` of the same shape at timestep ``t``."""
        b, f, c, h, w = x_t.shape
        frame = cond.frame.to(x_t.dtype)
        drop = cond.drop.to(x_t.device)
        frame = frame.to(x_t.device)
        if bool(drop.any()):
            frame = torch.where(drop[:, None, None, None], torch.zeros_like(frame), frame)
        tt = torch.as_tensor(t, device=x_t.device)
        if tt.ndim == 0:
            tt = tt.expand(b)
        if self.spec.residual:
            a = self.abar.to(x_t.device)[tt.long()].view(b, 1, 1, 1, 1)
            x_t = x_t - a.sqrt() * frame[:, None]
        inp = torch.cat([x_t.reshape(b, f * c, h, w), frame], 1)
        out = self.unet(inp, tt, class_labels=self.cond_mlp(self.pool(cond))).sample.reshape(b, f, c, h, w)
        if self.spec.residual:
            out = out - (1 - a).sqrt() * frame[:, None]
        return out

    def denoise(self) -> Any:
        """The frozen model as a sampler's ``denoise(x_t, t, cond)`` (no gradient)."""

        @torch.no_grad()
        def fn(x_t: torch.Tensor, t: int, cond: Cond) -> torch.Tensor:
            return self(x_t, t, cond)

        return fn

    def trainable_state(self) -> dict[str, torch.Tensor]:
        """Everything saved in ``model.safetensors`` (a CLIP encoder is not: it has its own folder)."""
        skip = "image." if getattr(self.image, "kind", "") == "clip" else None
        return {k: v.detach().contiguous() for k, v in self.state_dict().items() if not (skip and k.startswith(skip))}

    # ---------------------------------------------------------------------------------- folders
    def save(self, path: str | Path) -> None:
        from safetensors.torch import save_file

        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        (path / CONFIG_FILE).write_text(json.dumps(asdict(self.spec), indent=2) + "\n")
        save_file(self.trainable_state(), str(path / MODEL_FILE))

    @classmethod
    def load(cls, path: str | Path) -> "VideoPlanner":
        path = Path(path)
        if not (path / CONFIG_FILE).exists() or not (path / MODEL_FILE).exists():
            raise RobosteerError(f"no video model in {path} (expected {CONFIG_FILE} and {MODEL_FILE}; train one "
                                 "with robosteer video train)")
        from safetensors.torch import load_file

        spec = VideoSpec(**json.loads((path / CONFIG_FILE).read_text()))
        model = cls(spec)
        missing, unexpected = model.load_state_dict(load_file(str(path / MODEL_FILE)), strict=False)
        missing = [k for k in missing if not k.startswith("image.model.")]
        if missing or unexpected:
            raise RobosteerError(f"{path} does not match its config: missing {missing[:3]}, unexpected {unexpected[:3]}")
        return model.eval()


def resolve_model(run: str | Path) -> Path:
    """A model folder, or a run folder (its ``last`` checkpoint)."""
    run = Path(run)
    if (run / CONFIG_FILE).exists() and (run / MODEL_FILE).exists():
        return run
    if (run / "last" / MODEL_FILE).exists():
        return (run / "last").resolve()
    raise RobosteerError(f"no video model in {run} (a robosteer video train run folder, or its checkpoints/N)")


__all__ = ["VideoPlanner", "VideoSpec", "resolve_model"]
