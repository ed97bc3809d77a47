"""Samplers for a frozen video-diffusion planner: small pure functions over ``(denoise, scheduler, conditions)``.

``denoise(x_t, t, cond) -> v`` is the frozen model: ``x_t`` a batch of noisy videos ``[B, F, C, H, W]``, ``t`` an
integer timestep, ``cond`` a :class:`Cond` of the same batch; it returns the v-prediction. Nothing here
trains or changes the model: only the sampling procedure differs between samplers. Each video draws its noise
from its own generator (``seeds``), so a video does not depend on the batch it is sampled in.

* :func:`ddim` -- plain DDIM, eta 0 (AVDC's sampler).
* :func:`bidirectional` -- "Lightweight Adaptation of Pretrained Robot Manipulation Systems", section 3.2.1,
  eqs. 1-3: a forward pass conditioned on the start frame and a backward pass on the time-flipped noisy video
  conditioned on the goal frame give two clean-video estimates; they are blended with weight ``lam`` (eq. 1),
  re-noised to the current level with scale ``rho`` (eq. 2), and the DDIM update takes the blend and the
  model's noise estimate at the re-noised point (eq. 3; one more forward-condition pass). ``lam = 1`` is plain
  DDIM (the paper: "lambda = 1 recovers standard AVDC"); ``rho = 0`` draws no noise, so the sampler is then
  deterministic given the initial noise. Which passes carry the goal embedding (eq. 4) is the caller's choice
  of ``cond_bwd`` / ``cond_fwd``.
* :func:`vibid` -- the ViBiDSampler step ("ViBiDSampler: Enhancing Video Interpolation Using Bidirectional
  Diffusion Sampler", section 3, as its code does it), in variance-preserving DDIM form: classifier-free
  guidance on the start condition, DDS alignment (conjugate gradient pinning the last frame to the goal), a
  CFG++ step (the noise direction from the unconditional prediction), re-noise back to the current level, then
  the same on the flipped video conditioned on the goal with the start frame pinned, flipped back. It needs a
  model trained with condition dropout (its unconditional prediction).

The predicted frames of an AVDC-style model follow its condition frame, so the flipped video's last frame is
the first predicted frame, one step after the start: the backward pass and DDS pin the frames the paper's
construction pins, which sit one frame from the true endpoints.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, Callable

import torch

from robosteer.diffusion.schedule import abars, ddim_update, split_v
from robosteer.errors import RobosteerError


@dataclass
class Cond:
    """The conditions of a batch: the condition frame ``[B, C, H, W]`` in [-1, 1], condition tokens
    ``[B, L, D]`` with their mask ``[B, L]`` (True = present), and ``drop`` ``[B]`` (True = the unconditional
    prediction: null text and no frame, as trained with condition dropout)."""

    frame: torch.Tensor
    tokens: torch.Tensor
    mask: torch.Tensor
    drop: torch.Tensor | None = None

    def __post_init__(self) -> None:
        if self.drop is None:
            self.drop = torch.zeros(self.frame.shape[0], dtype=torch.bool, device=self.tokens.device)

    @property
    def n(self) -> int:
        return int(self.frame.shape[0])

    def unconditional(self) -> "Cond":
        return replace(self, drop=torch.ones(self.n, dtype=torch.bool, device=self.tokens.device))

    def with_frame(self, frame: torch.Tensor) -> "Cond":
        return replace(self, frame=frame)

    def with_token(self, token: torch.Tensor) -> "Cond":
        """One more token ``[B, D]`` appended (eq. 4's ``[c_text; c_goal]``)."""
        ones = torch.ones(self.n, 1, dtype=torch.bool, device=self.mask.device)
        return replace(self, tokens=torch.cat([self.tokens, token[:, None].to(self.tokens)], 1),
                       mask=torch.cat([self.mask, ones], 1))

    @staticmethod
    def cat(parts: "list[Cond]") -> "Cond":
        """Stacked along the batch, tokens padded to the longest (masked out)."""
        L = max(p.tokens.shape[1] for p in parts)
        toks, masks = [], []
        for p in parts:
            pad = L - p.tokens.shape[1]
            toks.append(torch.nn.functional.pad(p.tokens, (0, 0, 0, pad)))
            masks.append(torch.nn.functional.pad(p.mask, (0, pad), value=False))
        dev = parts[0].tokens.device
        return Cond(torch.cat([p.frame for p in parts]), torch.cat(toks), torch.cat([m.to(dev) for m in masks]),
                    torch.cat([p.drop.to(dev) for p in parts]))


Denoise = Callable[[torch.Tensor, int, Cond], torch.Tensor]


def generators(seeds: list[int]) -> list[torch.Generator]:
    return [torch.Generator().manual_seed(int(s)) for s in seeds]


def randn(gens: list[torch.Generator], shape: tuple[int, ...]) -> torch.Tensor:
    """One standard-normal draw of ``shape`` per video, each from its own generator: ``[len(gens), *shape]``."""
    return torch.stack([torch.randn(shape, generator=g) for g in gens])


def initial_noise(seeds: list[int], shape: tuple[int, ...]) -> tuple[torch.Tensor, list[torch.Generator]]:
    """The starting noise of each video and the generators its later draws continue from."""
    gens = generators(seeds)
    return randn(gens, shape), gens


def flip(x: torch.Tensor) -> torch.Tensor:
    """Reverse the frame axis of videos ``[B, F, ...]``."""
    return torch.flip(x, dims=[1])


def ddim(denoise: Denoise, sched: Any, cond: Cond, noise: torch.Tensor) -> torch.Tensor:
    """Plain DDIM (eta 0) from ``noise`` ``[B, F, C, H, W]``: AVDC's sampler."""
    x = noise
    for t in sched.timesteps.tolist():
        a, ap = abars(sched, t)
        x0, eps = split_v(denoise(x, t, cond), x, a)
        x = ddim_update(x0, eps, ap)
    return x


def check_unit(name: str, value: float) -> float:
    value = float(value)
    if not 0.0 <= value <= 1.0:
        raise RobosteerError(f"{name} must lie in [0, 1], got {value}")
    return value


def bidirectional(denoise: Denoise, sched: Any, cond_fwd: Cond, cond_bwd: Cond, noise: torch.Tensor,
                  gens: list[torch.Generator], lam: float = 0.5, rho: float = 1.0) -> torch.Tensor:
    """Bidirectional DDIM (eqs. 1-3). ``cond_bwd`` holds the goal frame as its condition frame (and the goal
    token when the backward pass carries it). Per step, two batched model calls: forward + backward, then the
    noise estimate at the re-noised blend."""
    lam, rho = check_unit("lambda", lam), check_unit("rho", rho)
    if lam == 1.0:
        return ddim(denoise, sched, cond_fwd, noise)
    both = Cond.cat([cond_fwd, cond_bwd])
    x = noise
    n = x.shape[0]
    for t in sched.timesteps.tolist():
        a, ap = abars(sched, t)
        v = denoise(torch.cat([x, flip(x)]), t, both)
        x0_f, _ = split_v(v[:n], x, a)
        x0_b, _ = split_v(v[n:], flip(x), a)
        x0 = lam * x0_f + (1.0 - lam) * flip(x0_b)  # eq. 1
        x_re = a ** 0.5 * x0  # eq. 2
        if rho > 0:
            x_re = x_re + rho * (1.0 - a) ** 0.5 * randn(gens, tuple(x.shape[1:])).to(x.device)
        _, eps = split_v(denoise(x_re, t, cond_fwd), x_re, a)
        x = ddim_update(x0, eps, ap)  # eq. 3
    return x


def conjugate_gradient(A: Callable[[torch.Tensor], torch.Tensor], b: torch.Tensor, x: torch.Tensor,
                       iters: int = 5, tol: float = 1e-5) -> torch.Tensor:
    """``iters`` conjugate-gradient iterations on ``A x = b`` from ``x`` (A symmetric positive semi-definite),
    each video its own system (inner products over all but the batch axis)."""
    dims = tuple(range(1, x.ndim))
    r = b - A(x)
    p = r.clone()
    rs = (r * r).sum(dims, keepdim=True)
    for _ in range(iters):
        if float(rs.max().sqrt()) < tol:
            break
        Ap = A(p)
        alpha = rs / (p * Ap).sum(dims, keepdim=True).clamp_min(1e-30)
        x = x + alpha * p
        r = r - alpha * Ap
        rs_new = (r * r).sum(dims, keepdim=True)
        p = r + (rs_new / rs.clamp_min(1e-30)) * p
        rs = rs_new
    return x


def dds_pin_last(x0: torch.Tensor, frame: torch.Tensor, iters: int = 5) -> torch.Tensor:
    """DDS data consistency ("Decomposed Diffusion Sampler", section 3): solve ``A^T A x = A^T y`` by conjugate
    gradient from ``x0``, ``A`` keeping the last frame, ``y`` the known frame ``[B, C, H, W]`` there. The
    operator is a projector, so this pins the last frame to ``frame`` and leaves the rest as it was."""
    mask = torch.zeros_like(x0)
    mask[:, -1] = 1.0
    y = torch.zeros_like(x0)
    y[:, -1] = frame
    return conjugate_gradient(lambda z: mask * z, mask * y, x0, iters)


def _vibid_half(denoise: Denoise, x: torch.Tensor, t: int, a: float, ap: float, cond: Cond, pin: torch.Tensor,
                scale: float, dds_iters: int) -> torch.Tensor:
    n = x.shape[0]
    v = denoise(torch.cat([x, x]), t, Cond.cat([cond.unconditional(), cond]))
    x0_u, eps_u = split_v(v[:n], x, a)
    x0_c, _ = split_v(v[n:], x, a)
    x0 = x0_u + scale * (x0_c - x0_u)  # classifier-free guidance on the clean estimate
    x0 = dds_pin_last(x0, pin, dds_iters)
    return ddim_update(x0, eps_u, ap)  # CFG++: the unconditional noise direction


def vibid(denoise: Denoise, sched: Any, cond_start: Cond, cond_goal: Cond, start: torch.Tensor, goal: torch.Tensor,
          noise: torch.Tensor, gens: list[torch.Generator], scale: float = 1.0, scale_flip: float = 1.0,
          dds_iters: int = 5) -> torch.Tensor:
    """The ViBiD sampler: per step a guided forward half-step pinned to ``goal`` ``[B, C, H, W]``, re-noise back to
    the current level, and a guided half-step on the flipped video pinned to ``start``, flipped back."""
    x = noise
    for t in sched.timesteps.tolist():
        a, ap = abars(sched, t)
        x = _vibid_half(denoise, x, t, a, ap, cond_start, goal, scale, dds_iters)
        ratio = a / ap
        x = ratio ** 0.5 * x + (1.0 - ratio) ** 0.5 * randn(gens, tuple(x.shape[1:])).to(x.device)  # back to level t
        y = _vibid_half(denoise, flip(x), t, a, ap, cond_goal, start, scale_flip, dds_iters)
        x = flip(y)
    return x


SAMPLERS = ("ddim", "bidir", "vibid")


__all__ = ["Cond", "SAMPLERS", "bidirectional", "check_unit", "conjugate_gradient", "ddim", "dds_pin_last", "flip",
           "generators", "initial_noise", "randn", "vibid"]
