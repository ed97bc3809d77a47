"""The counter-based sampling noise: exact Exp(1) draws from (seed, token index, token id), the same alone or in any
batch, and an exponential race over it that samples each token with its probability."""

from __future__ import annotations

import math

import torch

from robosteer.planners.noise import exp_noise, race, row_keys, token_codes


def test_noise_is_exponential_and_independent_across_rows_indices_and_tokens():
    keys = row_keys(range(4000))
    codes = token_codes(50)
    a, b = exp_noise(keys, 0, codes), exp_noise(keys, 1, codes)  # [4000, 50] each
    for e in (a, b):
        assert e.min() > 0
        assert abs(e.mean().item() - 1.0) < 0.01  # Exp(1): mean 1, P(E > 1) = 1/e, variance 1
        assert abs((e > 1).float().mean().item() - math.exp(-1)) < 0.005
        assert abs(e.var().item() - 1.0) < 0.03
    flat = torch.stack([a.flatten(), b.flatten()])
    assert abs(torch.corrcoef(flat)[0, 1].item()) < 0.01  # token index t and t+1
    assert abs(torch.corrcoef(torch.stack([a[:, 0], a[:, 1]]))[0, 1].item()) < 0.05  # neighbouring token ids
    assert abs(torch.corrcoef(torch.stack([a[:-1].flatten(), a[1:].flatten()]))[0, 1].item()) < 0.01  # seeds s, s+1


def test_noise_of_a_row_depends_on_its_key_and_index_only():
    keys = row_keys([5, 2**40 + 3, 123456789012345])
    codes = token_codes(201)
    t = torch.tensor([0, 7, 3])
    together = exp_noise(keys, t, codes)
    for i in range(3):
        alone = exp_noise(keys[i : i + 1], t[i : i + 1], codes)
        assert torch.equal(alone[0], together[i])
    assert not torch.equal(exp_noise(keys, 0, codes), exp_noise(keys, 1, codes))
    assert not torch.equal(row_keys([2**40 + 3]), row_keys([3]))  # the seed's high bits count


def test_the_race_samples_each_token_with_its_probability():
    p = torch.tensor([0.5, 0.3, 0.15, 0.05])
    keys = row_keys(range(20000))
    picks = race(p.expand(20000, 4), exp_noise(keys, 2, token_codes(4)))
    freq = torch.bincount(picks, minlength=4).float() / 20000
    assert torch.allclose(freq, p, atol=0.01)
    chi2 = (((freq - p) * 20000) ** 2 / (p * 20000)).sum().item()
    assert chi2 < 16.3  # 3 degrees of freedom, p = 0.001


def test_the_extreme_integers_give_finite_positive_draws():
    from robosteer.planners.noise import _uniform

    x = torch.tensor([0, 1, 2**31, 2**32 - 2, 2**32 - 1])
    u = _uniform(x)
    assert (u > 0).all() and (u < 1).all()
    e = -torch.log(u)
    assert torch.isfinite(e).all() and (e > 0).all()  # an Exp draw of 0 would let a token of probability 0 win
    p = torch.tensor([[0.0, 1.0, 0.0]])
    assert race(p, e[3:4, None].expand(1, 3)).item() == 1


def test_the_cpu_and_the_tensor_paths_draw_the_same_noise():
    """On the CPU the integers go through numpy, on a device through torch ops (the graph decode's): both, on the
    same keys, give the same draws to the bit."""
    import robosteer.planners.noise as nz

    keys, codes, t = row_keys(range(64)), token_codes(201), torch.arange(64) % 9
    fast = exp_noise(keys, t, codes)
    r = nz._mix(keys ^ ((t * nz._GOLD) & nz.M32))
    slow = -torch.log(nz._uniform(nz._mix(nz._mix(r[:, None] ^ codes[None, :]))))
    assert torch.equal(fast, slow)
    assert torch.equal(exp_noise(keys, 3, codes), exp_noise(keys, torch.full((64,), 3), codes))
