"""Generating videos with a frozen planner: conditions built from frames, instructions and goal images, then
one of the samplers of :mod:`robosteer.diffusion.samplers`.

``SamplerSpec.goal_embed`` says which pass carries the goal image's embedding (eq. 4): ``backward`` (the
paper's method: the backward pass only), ``forward`` (the "goal embedding forward only" ablation: plain DDIM
with the goal token), or ``none``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from robosteer.diffusion.samplers import SAMPLERS, bidirectional, check_unit, ddim, initial_noise, vibid
from robosteer.diffusion.schedule import make_scheduler
from robosteer.errors import RobosteerError

GOAL_EMBED = ("backward", "forward", "none")


@dataclass
class SamplerSpec:
    sampler: str = "ddim"  # ddim | bidir | vibid
    lam: float = 0.5  # bidir: weight of the forward pass (eq. 1)
    rho: float = 1.0  # bidir: re-noise scale (eq. 2)
    goal_embed: str = "none"  # backward | forward | none (eq. 4)
    steps: int = 10  # DDIM sampling steps
    cfg_scale: float = 1.0  # vibid: guidance on the start condition
    cfg_scale_flip: float = 1.0  # vibid: guidance on the goal condition
    dds_iters: int = 5  # vibid: conjugate-gradient iterations of DDS

    def __post_init__(self) -> None:
        if self.sampler not in SAMPLERS:
            from robosteer.registry import did_you_mean

            raise RobosteerError(f"unknown sampler {self.sampler!r}{did_you_mean(self.sampler, list(SAMPLERS))}")
        if self.goal_embed not in GOAL_EMBED:
            raise RobosteerError(f"--goal-embed must be one of {', '.join(GOAL_EMBED)}, got {self.goal_embed!r}")
        check_unit("lambda", self.lam)
        check_unit("rho", self.rho)
        if self.steps < 1 or self.dds_iters < 0:
            raise RobosteerError("sampling steps must be >= 1 and dds_iters >= 0")

    @property
    def needs_goal(self) -> bool:
        return self.sampler != "ddim" or self.goal_embed != "none"

    def label(self) -> str:
        if self.sampler == "ddim":
            return "ddim" + ("+goal-fwd" if self.goal_embed == "forward" else "")
        if self.sampler == "bidir":
            return f"bidir(lam={self.lam:g},rho={self.rho:g})" + ("+goal" if self.goal_embed == "backward" else "")
        return f"vibid(cfg={self.cfg_scale:g})" + ("+goal" if self.goal_embed == "backward" else "")


def check_goals(goals: Any, n: int, size: int) -> np.ndarray:
    """Goal images as uint8 ``[n, size, size, 3]``, or one clear error."""
    if goals is None:
        raise RobosteerError("this sampler needs goal images (--goal sim or --goal generator)")
    g = np.asarray(goals)
    if g.ndim != 4 or g.shape[0] != n or g.shape[1:] != (size, size, 3):
        raise RobosteerError(f"goal images must be [{n}, {size}, {size}, 3] (the model's frames), got {tuple(g.shape)}")
    if g.dtype != np.uint8:
        raise RobosteerError(f"goal images must be uint8, got {g.dtype}")
    return g


@torch.no_grad()
def generate(model: Any, instructions: list[str], frames: np.ndarray, spec: SamplerSpec, seeds: list[int],
             goals: np.ndarray | None = None, chunk: int = 64) -> np.ndarray:
    """uint8 ``[B, F, S, S, 3]``: the predicted frames after each condition frame ``frames[i]``."""
    frames = np.asarray(frames)
    n = len(frames)
    if not (len(instructions) == len(seeds) == n):
        raise RobosteerError("generate needs one instruction and one seed per frame")
    size = model.spec.size
    if spec.needs_goal:
        goals = check_goals(goals, n, size)
    out = []
    for lo in range(0, n, chunk):
        sl = slice(lo, lo + chunk)
        out.append(_generate(model, instructions[sl], frames[sl], spec, seeds[sl],
                             None if goals is None else goals[sl]))
    return np.concatenate(out)


def _generate(model: Any, instructions: list[str], frames: np.ndarray, spec: SamplerSpec, seeds: list[int],
              goals: np.ndarray | None) -> np.ndarray:
    s = model.spec
    sched = make_scheduler(s.train_steps, spec.steps)
    denoise = model.denoise()
    noise, gens = initial_noise(seeds, (s.frames, 3, s.size, s.size))
    dev = next(model.parameters()).device
    noise = noise.to(dev)
    fwd = model.condition(instructions, frames)
    emb = model.goal_embedding(goals) if spec.goal_embed != "none" else None
    if spec.goal_embed == "forward":
        fwd = fwd.with_token(emb)
    if spec.sampler == "ddim":
        x = ddim(denoise, sched, fwd, noise)
    else:
        bwd = model.condition(instructions, goals)
        if spec.goal_embed == "backward":
            bwd = bwd.with_token(emb)
        if spec.sampler == "bidir":
            x = bidirectional(denoise, sched, fwd, bwd, noise, gens, spec.lam, spec.rho)
        else:
            x = vibid(denoise, sched, fwd, bwd, fwd.frame, bwd.frame, noise, gens, spec.cfg_scale,
                      spec.cfg_scale_flip, spec.dds_iters)
    video = ((x.clamp(-1, 1) + 1) * 127.5).round().to(torch.uint8)
    return video.permute(0, 1, 3, 4, 2).cpu().numpy()


def sample_sheet(model: Any, videos: Any, task_pos: dict[int, int], path: str | Path, seed: int = 0, rows: int = 6,
                 spec: SamplerSpec | None = None) -> Path:
    """A PNG: per row, a held-out episode's first frame, the expert's next frames as the planner is trained to
    see them, and the generated frames (plain DDIM by default). ``task_pos`` maps the videos' task ids to the
    model's instructions."""
    from PIL import Image

    spec = spec or SamplerSpec()
    F = model.spec.frames
    eps = []
    for t in np.unique(videos.task):  # one episode per task first, then more
        eps.append(int(np.nonzero(videos.task == t)[0][0]))
    eps = eps[:rows]
    starts = videos.start[eps]
    idx = starts[:, None] + np.linspace(0, 1, F + 1)[None] * (videos.length[eps][:, None] - 1)
    idx = idx.round().astype(np.int64)
    truth = videos.frames[idx]
    instr = [model.spec.instructions[task_pos[int(videos.task[e])]] for e in eps]
    gen = generate(model, instr, truth[:, 0], spec, [seed + i for i in range(len(eps))],
                   goals=truth[:, -1] if spec.needs_goal else None)
    gap = np.full((truth.shape[2], 2, 3), 255, np.uint8)
    lines = [np.concatenate([truth[i, 0], gap, *truth[i, 1:], gap, *gen[i]], 1) for i in range(len(eps))]
    sheet = np.concatenate(lines, 0)
    img = Image.fromarray(sheet).resize((sheet.shape[1] * 3, sheet.shape[0] * 3), Image.NEAREST)
    path = Path(path)
    img.save(path)
    return path


__all__ = ["GOAL_EMBED", "SamplerSpec", "check_goals", "generate", "sample_sheet"]
