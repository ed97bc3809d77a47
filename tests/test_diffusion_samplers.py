"""The video planner's schedule and samplers on hand-checkable denoisers: a model that knows the clean video
exactly (a point mass) must be sampled back to it, the blend of eq. 1 must come out where the formula puts it,
and the degenerate settings must reduce to plain DDIM."""

import math

import pytest
import torch

pytest.importorskip("diffusers")

from robosteer.diffusion.samplers import (Cond, bidirectional, conjugate_gradient, ddim, dds_pin_last, flip,
                                          initial_noise, vibid)
from robosteer.diffusion.schedule import (abars, add_noise, avdc_cosine_betas, ddim_update, make_scheduler,
                                          min_snr_weight, split_v, v_target)
from robosteer.errors import RobosteerError

SHAPE = (4, 3, 2, 2)  # frames, channels, height, width


def cond(frame_value: float, n: int = 2, tokens: int = 1) -> Cond:
    frame = torch.full((n, 3, 2, 2), frame_value)
    return Cond(frame, torch.zeros(n, tokens, 5), torch.ones(n, tokens, dtype=torch.bool))


def oracle(target_of):
    """A denoiser that knows the clean video: v such that split_v gives x0 = target_of(cond) exactly."""

    def denoise(x_t, t, c):
        sched = make_scheduler()
        a = float(sched.alphas_cumprod[t])
        x0 = target_of(c)
        eps = (x_t - a ** 0.5 * x0) / (1 - a) ** 0.5
        return v_target(x0, eps, a)

    return denoise


def ramp(c: Cond) -> torch.Tensor:
    """A video whose frame k is the condition frame times (k + 1) / 8: distinct per frame, so flips show."""
    k = torch.arange(1, SHAPE[0] + 1, dtype=torch.float32).view(1, -1, 1, 1, 1) / 8
    return c.frame[:, None] * k


def test_cosine_schedule_matches_avdc_and_sampling_times():
    sched = make_scheduler(100, 10)
    assert torch.allclose(sched.betas.double(), avdc_cosine_betas(100), atol=1e-6)
    assert sched.timesteps.tolist() == [99, 89, 79, 69, 59, 49, 39, 29, 19, 9]
    assert abars(sched, 9)[1] == 1.0  # the last step lands on the clean video


def test_ddim_step_equals_diffusers_step():
    sched = make_scheduler(100, 10)
    g = torch.Generator().manual_seed(0)
    x, v = torch.randn((2, *SHAPE), generator=g), torch.randn((2, *SHAPE), generator=g)
    for t in (99, 49, 9):
        a, ap = abars(sched, t)
        x0, eps = split_v(v, x, a)
        ours = ddim_update(x0, eps, ap)
        theirs = sched.step(v, t, x, eta=0.0, use_clipped_model_output=True).prev_sample
        assert torch.allclose(ours, theirs, atol=1e-5)


def test_split_v_hand_computed():
    a = 0.64  # sqrt 0.8, sqrt(1 - a) 0.6
    x0, eps = split_v(torch.tensor([0.5]), torch.tensor([0.25]), a, clip=False)
    assert x0.item() == pytest.approx(0.8 * 0.25 - 0.6 * 0.5)  # -0.1
    assert eps.item() == pytest.approx((0.25 - 0.8 * -0.1) / 0.6)  # 0.55
    assert add_noise(x0, eps, a).item() == pytest.approx(0.25)
    x0c, _ = split_v(torch.tensor([-5.0]), torch.tensor([0.0]), a)
    assert x0c.item() == 1.0  # clipped to the data range
    assert min_snr_weight(torch.tensor([0.5])).item() == pytest.approx(1 / 2)  # snr 1 -> min(1, 5) / 2


def test_ddim_recovers_a_point_mass():
    sched = make_scheduler(100, 10)
    c = cond(0.8)
    noise, _ = initial_noise([0, 1], SHAPE)
    out = ddim(oracle(ramp), sched, c, noise)
    assert torch.allclose(out, ramp(c), atol=1e-5)


def test_bidirectional_blend_lands_where_eq1_puts_it():
    sched = make_scheduler(100, 5)
    fwd, bwd = cond(0.8), cond(-0.4)
    noise, gens = initial_noise([3, 4], SHAPE)
    lam = 0.3
    out = bidirectional(oracle(ramp), sched, fwd, bwd, noise, gens, lam=lam, rho=0.5)
    want = lam * ramp(fwd) + (1 - lam) * flip(ramp(bwd))
    assert torch.allclose(out, want, atol=1e-5)


def test_bidirectional_lambda_one_is_plain_ddim_bit_for_bit():
    sched = make_scheduler(100, 10)
    g = torch.Generator().manual_seed(1)
    w = torch.randn(SHAPE, generator=g)

    def model(x, t, c):  # any deterministic function of its inputs
        return torch.tanh(x * w + c.frame[:, None] * 0.1 + t / 100)

    noise, gens = initial_noise([5, 6], SHAPE)
    plain = ddim(model, sched, cond(0.2), noise)
    bi = bidirectional(model, sched, cond(0.2), cond(-0.7), noise, gens, lam=1.0, rho=1.0)
    assert torch.equal(plain, bi)


def test_bidirectional_rho_zero_is_deterministic_and_rho_positive_is_not():
    sched = make_scheduler(100, 4)

    def model(x, t, c):
        return torch.sin(x + c.frame[:, None])

    noise, _ = initial_noise([7, 8], SHAPE)
    outs = [bidirectional(model, sched, cond(0.2), cond(-0.5), noise, initial_noise([s, s + 1], SHAPE)[1],
                          lam=0.5, rho=0.0) for s in (10, 20)]
    assert torch.equal(outs[0], outs[1])
    noisy = [bidirectional(model, sched, cond(0.2), cond(-0.5), noise, initial_noise([s, s + 1], SHAPE)[1],
                           lam=0.5, rho=1.0) for s in (10, 20)]
    assert not torch.allclose(noisy[0], noisy[1])


def test_bidirectional_rejects_out_of_range_weights():
    sched = make_scheduler(100, 2)
    noise, gens = initial_noise([0, 1], SHAPE)
    for lam, rho in ((1.5, 0.5), (-0.1, 0.5), (0.5, 1.2)):
        with pytest.raises(RobosteerError, match="must lie in"):
            bidirectional(oracle(ramp), sched, cond(0.1), cond(0.1), noise, gens, lam=lam, rho=rho)


def test_conjugate_gradient_solves_a_small_spd_system():
    A = torch.tensor([[4.0, 1.0], [1.0, 3.0]])
    b = torch.tensor([[1.0, 2.0]])
    x = conjugate_gradient(lambda z: z @ A, b, torch.zeros(1, 2), iters=2)
    assert torch.allclose(x, torch.linalg.solve(A, b[0])[None], atol=1e-5)


def test_dds_pins_the_last_frame_and_keeps_the_rest():
    x0 = torch.randn(2, *SHAPE)
    frame = torch.full((2, 3, 2, 2), 0.25)
    out = dds_pin_last(x0, frame)
    assert torch.allclose(out[:, -1], frame, atol=1e-6)
    assert torch.equal(out[:, :-1], x0[:, :-1])


def test_vibid_ends_on_the_start_frame_pinned_and_guidance_one_is_the_conditional_model():
    sched = make_scheduler(100, 3)
    start, goal = cond(0.6), cond(-0.6)
    noise, gens = initial_noise([0, 1], SHAPE)

    def target(c):  # unconditional rows predict zeros; conditional rows the ramp of their frame
        return torch.where(c.drop[:, None, None, None, None], torch.zeros(1), ramp(c))

    out = vibid(oracle(target), sched, start, goal, start.frame, goal.frame, noise, gens, scale=1.0, scale_flip=1.0)
    assert torch.allclose(out[:, 0], start.frame, atol=1e-5)  # the backward half pins it last
    # with scale 1 and an oracle, the final clean estimate is the flipped conditional video with its last frame pinned
    want = flip(ramp(goal))
    assert torch.allclose(out[:, 1:], want[:, 1:], atol=1e-5)


def test_cond_cat_pads_tokens_and_masks_them():
    a, b = cond(0.0, n=1, tokens=1), cond(0.0, n=2, tokens=2)
    both = Cond.cat([a, b])
    assert both.tokens.shape == (3, 2, 5)
    assert both.mask.tolist() == [[True, False], [True, True], [True, True]]
    assert both.with_token(torch.ones(3, 5)).mask.shape == (3, 3)
    assert math.isclose(float(both.unconditional().drop.float().mean()), 1.0)


def test_unknown_sampler_and_goal_task_list_their_choices_once():
    from robosteer.diffusion.sample import SamplerSpec
    from robosteer.envs.memtable.goal import task_id
    from robosteer.errors import RobosteerError

    with pytest.raises(RobosteerError) as e:
        SamplerSpec("nope")
    assert str(e.value) == "unknown sampler 'nope'; choose from bidir, ddim, vibid"
    with pytest.raises(RobosteerError) as e:
        task_id("nope")
    assert str(e.value).count("press_button") == 1 and str(e.value).endswith("(or an index 0..9)")
    with pytest.raises(RobosteerError, match="did you mean 'press_button'"):
        task_id("press_buton")
