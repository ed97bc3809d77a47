"""The noise schedule of the video planner, and the few closed forms the samplers share.

The schedule is diffusers' :class:`~diffusers.DDIMScheduler` set up as AVDC's MetaWorld model is: 100 training
steps, the cosine schedule of "Improved Denoising Diffusion Probabilistic Models" (section 3.2; diffusers'
``squaredcos_cap_v2`` gives the same betas as AVDC's ``cosine_beta_schedule``, tested), v-prediction, the
predicted clean video clipped to [-1, 1], and AVDC's sampling times (``trailing`` spacing: 99, 89, ..., 9 for
10 steps, the last step landing on the clean video).

Tensors are videos ``[B, F, C, H, W]`` in [-1, 1]; ``abar`` is the cumulative product of alphas at a timestep,
a float or a tensor broadcastable to the video.
"""

from __future__ import annotations

import math
from typing import Any

import torch

TRAIN_STEPS = 100


def make_scheduler(train_steps: int = TRAIN_STEPS, sample_steps: int = 10) -> Any:
    """A DDIM scheduler with ``sample_steps`` set (a fresh one per sampling call keeps calls independent)."""
    from diffusers import DDIMScheduler

    sched = DDIMScheduler(num_train_timesteps=train_steps, beta_schedule="squaredcos_cap_v2",
                          prediction_type="v_prediction", timestep_spacing="trailing", clip_sample=True,
                          clip_sample_range=1.0, set_alpha_to_one=True)
    sched.set_timesteps(sample_steps)
    return sched


def avdc_cosine_betas(train_steps: int, s: float = 0.008) -> torch.Tensor:
    """AVDC's ``cosine_beta_schedule`` (float64), written out to check diffusers' schedule against it."""
    x = torch.linspace(0, train_steps, train_steps + 1, dtype=torch.float64)
    ac = torch.cos(((x / train_steps) + s) / (1 + s) * math.pi * 0.5) ** 2
    ac = ac / ac[0]
    return torch.clip(1 - (ac[1:] / ac[:-1]), 0, 0.999)


def split_v(v: torch.Tensor, x_t: torch.Tensor, abar: Any, clip: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """``(x0, eps)`` from a v-prediction at ``x_t``: ``x0 = sqrt(abar) x_t - sqrt(1 - abar) v``, clipped to
    [-1, 1], and eps re-derived from the clipped x0 (as AVDC and diffusers' ``use_clipped_model_output`` do),
    so that ``x_t = sqrt(abar) x0 + sqrt(1 - abar) eps`` holds exactly."""
    a, b = _sqrt(abar), _sqrt(1 - abar)
    x0 = a * x_t - b * v
    if clip:
        x0 = x0.clamp(-1.0, 1.0)
    return x0, (x_t - a * x0) / b


def v_target(x0: torch.Tensor, eps: torch.Tensor, abar: Any) -> torch.Tensor:
    """The v-prediction training target ``sqrt(abar) eps - sqrt(1 - abar) x0`` ("Progressive Distillation",
    section 4)."""
    return _sqrt(abar) * eps - _sqrt(1 - abar) * x0


def add_noise(x0: torch.Tensor, eps: torch.Tensor, abar: Any) -> torch.Tensor:
    """``x_t = sqrt(abar) x0 + sqrt(1 - abar) eps``."""
    return _sqrt(abar) * x0 + _sqrt(1 - abar) * eps


def ddim_update(x0: torch.Tensor, eps: torch.Tensor, abar_prev: Any) -> torch.Tensor:
    """The deterministic DDIM step (eta 0): ``x_{t-1} = sqrt(abar_prev) x0 + sqrt(1 - abar_prev) eps``."""
    return _sqrt(abar_prev) * x0 + _sqrt(1 - abar_prev) * eps


def min_snr_weight(abar: torch.Tensor, gamma: float = 5.0) -> torch.Tensor:
    """Min-SNR-gamma loss weight for a v-prediction loss ("Efficient Diffusion Training via Min-SNR Weighting
    Strategy", section 3.4): ``min(snr, gamma) / (snr + 1)``, snr = abar / (1 - abar)."""
    snr = abar / (1 - abar)
    return snr.clamp(max=gamma) / (snr + 1)


def abars(sched: Any, t: int) -> tuple[float, float]:
    """``(abar_t, abar_prev)`` of sampling time ``t`` on ``sched``. ``prev = t - num_train_timesteps // steps``,
    as diffusers' DDIM step computes it: the next time in the sampling order when the step count divides the
    training timesteps (100 by default), a time off that grid otherwise. ``prev < 0`` is the clean video (abar 1)."""
    prev = t - sched.config.num_train_timesteps // sched.num_inference_steps
    a = float(sched.alphas_cumprod[t])
    ap = float(sched.alphas_cumprod[prev]) if prev >= 0 else float(sched.final_alpha_cumprod)
    return a, ap


def _sqrt(x: Any) -> Any:
    return x.sqrt() if isinstance(x, torch.Tensor) else math.sqrt(x)


__all__ = ["TRAIN_STEPS", "abars", "add_noise", "avdc_cosine_betas", "ddim_update", "make_scheduler",
           "min_snr_weight", "split_v", "v_target"]
