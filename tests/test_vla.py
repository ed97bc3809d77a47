"""The frozen-VLA lever: action tokens, soft prompt and attention prefix on a tiny Llama."""

import numpy as np
import pytest

from robosteer.errors import RobosteerError
from robosteer.vla.action_tokenizer import ActionStats, ActionTokenizer, binarize_gripper


def test_action_tokens_follow_openvla_by_hand():
    tok = ActionTokenizer(vocab_size=1000)
    # edges linspace(-1, 1, 256): -1 is bin 1 (id 999), 0 falls in bin 128 (edges 127 and 128 straddle it),
    # 1 is bin 256 (id 744), and 1.5 is clipped to 1
    ids = tok.encode(np.array([-1.0, 0.0, 1.0, 1.5, -7.0]))
    assert ids.tolist() == [999, 872, 744, 744, 999] and tok.clipped == 2
    assert tok.first_id == 744 and tok.is_action(ids).all() and not tok.is_action(np.array([743])).any()
    # decoding through bin centres: id 999 -> centre 0 = -1 + 1/255; id 744 -> the last, 1 - 1/255; id 872 -> 0
    np.testing.assert_allclose(tok.decode(np.array([999, 744, 872])), [-1 + 1 / 255, 1 - 1 / 255, 0.0], atol=1e-15)
    assert tok.half_bin == pytest.approx(1 / 255)


def test_round_trip_is_within_half_a_bin_and_ids_stay_in_the_last_256():
    tok = ActionTokenizer(vocab_size=32000)
    a = np.random.default_rng(0).uniform(-1, 1, size=(4096, 7))
    ids = tok.encode(a)
    assert ids.min() >= 32000 - 256 and ids.max() <= 31999 and tok.clipped == 0
    assert np.abs(tok.decode(ids) - a).max() <= tok.half_bin + 1e-12
    with pytest.raises(RobosteerError, match="no room"):
        ActionTokenizer(vocab_size=100)
    with pytest.raises(RobosteerError, match="NaN"):
        tok.encode(np.array([np.nan]))


def test_unnormalisation_uses_q01_q99_on_masked_dimensions_only(tmp_path):
    st = ActionStats(q01=[-0.5, 0.0, 0.0], q99=[1.5, 2.0, 1.0], mask=[True, True, False])
    # 0.5 (a + 1)(q99 - q01) + q01: a = 0 -> the midpoints 0.5 and 1.0; the gripper passes through
    np.testing.assert_allclose(st.unnormalize(np.array([0.0, 1.0, 0.7])), [0.5, 2.0, 0.7])
    np.testing.assert_allclose(st.normalize(st.unnormalize(np.array([-0.3, 0.9, 0.2]))), [-0.3, 0.9, 0.2])
    st.save(tmp_path)
    back = ActionStats.load(tmp_path)
    assert back == st
    with pytest.raises(RobosteerError, match="action_stats.json"):
        ActionStats.load(tmp_path / "nope")
    data = np.random.default_rng(1).normal(size=(10_000, 2))
    got = ActionStats.from_actions(data)
    np.testing.assert_allclose(got.q01, np.quantile(data, 0.01, axis=0))
    np.testing.assert_allclose(got.q99, np.quantile(data, 0.99, axis=0))
    assert got.q01[0] < -2.0 < 2.0 < got.q99[0]  # N(0, 1): the 1% and 99% quantiles are -+2.33
    assert list(got.mask) == [True, True]


def test_gripper_is_binarised_to_its_sign():
    a = np.array([[0.3, 0.9], [0.3, 0.1], [0.3, 0.5]])
    assert binarize_gripper(a)[:, 1].tolist() == [1.0, -1.0, 0.0] and a[0, 1] == 0.9  # input untouched


# ---------------------------------------------------------------- steering modules on a tiny Llama

BOS = 1


def _llama(seed: int = 0):
    import torch
    from transformers import LlamaConfig, LlamaForCausalLM

    torch.manual_seed(seed)
    cfg = LlamaConfig(vocab_size=300, hidden_size=32, intermediate_size=64, num_hidden_layers=2,
                      num_attention_heads=4, num_key_value_heads=2, max_position_embeddings=128,
                      bos_token_id=BOS, eos_token_id=2, pad_token_id=0, attn_implementation="sdpa")
    return LlamaForCausalLM(cfg).eval()


def _ids(b: int = 3, t: int = 12, seed: int = 0):
    import torch

    g = torch.Generator().manual_seed(seed)
    ids = torch.randint(3, 300, (b, t), generator=g)
    ids[:, 0] = BOS
    return ids


def test_soft_prompt_is_the_frozen_model_at_init_and_trains_only_phi():
    import torch

    from robosteer.vla.soft_prompt import SoftPromptModule

    model, ids = _llama(), _ids()
    with torch.no_grad():
        frozen = model(input_ids=ids).logits
    sp = SoftPromptModule(k=4, dim=32).attach(model, bos_id=BOS)
    assert sp.parameter_count() == 4 * 32
    assert not any(p.requires_grad for p in model.parameters())
    with torch.no_grad():
        assert torch.equal(model(input_ids=ids).logits, frozen)  # bit for bit at phi = 0
    loss = model(input_ids=ids).logits[:, -1].logsumexp(-1).sum()
    loss.backward()
    assert sp.phi.grad is not None and sp.phi.grad.abs().sum() > 0
    assert all(p.grad is None for p in model.parameters())
    with torch.no_grad():
        sp.phi.normal_()
        steered = model(input_ids=ids).logits
    assert not torch.allclose(steered, frozen)
    assert torch.equal(steered[:, 0], frozen[:, 0])  # BOS itself is not steered (causal: nothing before it)
    sp.detach()
    with torch.no_grad():
        assert torch.equal(model(input_ids=ids).logits, frozen)


def test_soft_prompt_finds_bos_under_left_padding_and_skips_decode_steps():
    import torch

    from robosteer.vla.soft_prompt import SoftPromptModule

    model = _llama()
    sp = SoftPromptModule(k=3, dim=32).attach(model, bos_id=BOS)
    with torch.no_grad():
        sp.phi.normal_()
    ids = _ids(1, 8, seed=3)
    padded = torch.cat([torch.zeros(1, 4, dtype=torch.long), ids], 1)
    mask = torch.cat([torch.zeros(1, 4, dtype=torch.long), torch.ones_like(ids)], 1)
    with torch.no_grad():
        alone = model(input_ids=ids).logits[0, -1]
        left = model(input_ids=padded, attention_mask=mask).logits[0, -1]
        torch.testing.assert_close(left, alone, atol=1e-5, rtol=1e-5)
        # a decode step with the cache: one token, no BOS, nothing added; equals the full-sequence pass
        import inspect

        name = "cache" if "cache" in inspect.signature(model.forward).parameters else "past_key_values"
        out = model(input_ids=ids[:, :-1], use_cache=True)
        step = model(input_ids=ids[:, -1:], **{name: getattr(out, name, None) or out.past_key_values}).logits[0, -1]
        torch.testing.assert_close(step, alone, atol=1e-5, rtol=1e-5)


def test_prepend_mode_shifts_positions_so_it_is_not_transparent_at_init():
    import torch

    from robosteer.vla.soft_prompt import SoftPromptModule

    model, ids = _llama(), _ids()
    sp = SoftPromptModule(k=4, dim=32, mode="prepend").attach(model, bos_id=BOS)
    emb = model.get_input_embeddings()(ids)
    embeds, mask = sp.prepend(emb, torch.ones_like(ids), ids)
    assert embeds.shape == (3, 16, 32) and mask.shape == (3, 16)
    assert torch.equal(embeds[:, 1:5], torch.zeros(3, 4, 32)) and torch.equal(embeds[:, 5:], emb[:, 1:])
    with torch.no_grad():
        frozen = model(input_ids=ids).logits[:, -1]
        shifted = model(inputs_embeds=embeds, attention_mask=mask).logits[:, -1]
    assert (shifted - frozen).abs().max() > 1e-3  # zero vectors still take positions and attention
    with pytest.raises(RobosteerError, match="another model size"):
        SoftPromptModule(k=4, dim=64).attach(model, bos_id=BOS)


def test_prefix_parameter_count_matches_openvla_7b_shapes():
    from robosteer.vla.prefix import AttentionPrefix

    assert AttentionPrefix(n_layers=32, n_kv=32, n_prefix=16, d_h=128).parameter_count() == 4_194_304


def _sample_with_cache(model, ids, steps: int, seed: int = 0):
    """Tokens sampled one at a time through the KV cache, with each one's log-probability."""
    import torch

    import inspect

    g = torch.Generator().manual_seed(seed)
    name = "cache" if "cache" in inspect.signature(model.forward).parameters else "past_key_values"  # 5.17 / 5.2x
    out = model(input_ids=ids, use_cache=True)
    past, logits = getattr(out, name, None) or out.past_key_values, out.logits[:, -1]
    toks, lps = [], []
    for _ in range(steps):
        logp = torch.log_softmax(logits, -1)
        t = torch.multinomial(logp.exp(), 1, generator=g)
        toks.append(t)
        lps.append(logp.gather(1, t))
        out = model(input_ids=t, use_cache=True, **{name: past})
        past, logits = getattr(out, name, None) or out.past_key_values, out.logits[:, -1]
    return torch.cat(toks, 1), torch.cat(lps, 1)


def test_gated_prefix_is_transparent_at_init_and_works_with_the_kv_cache():
    import torch
    import torch.nn.functional as F

    from robosteer.vla.prefix import _ORIGINAL_SDPA, AttentionPrefix

    model, ids = _llama(), _ids()
    with torch.no_grad():
        frozen = model(input_ids=ids).logits
    pre = AttentionPrefix.for_model(model, n_prefix=4, gate=True).attach(model)
    assert F.scaled_dot_product_attention is not _ORIGINAL_SDPA
    pre.init_keys(model, input_ids=ids[:1])
    assert pre.k.abs().mean() > 0 and torch.equal(pre.v, torch.zeros_like(pre.v))
    assert pre.parameter_count() == 2 * 2 * 2 * 4 * 8  # layers x (K, V) x kv heads x prefix x head dim
    with torch.no_grad():
        assert (model(input_ids=ids).logits - frozen).abs().max() <= 1e-6
    # trained: the prefix changes outputs, and sampling through the cache scores what teacher forcing scores
    with torch.no_grad():
        pre.v.normal_()
        pre.gate.fill_(1.0)
        assert (model(input_ids=ids).logits - frozen).abs().max() > 1e-3
        toks, lps = _sample_with_cache(model, ids, steps=6)
        full = torch.log_softmax(model(input_ids=torch.cat([ids, toks], 1)).logits, -1)
        forced = full[:, ids.shape[1] - 1 : -1].gather(-1, toks[..., None])[..., 0]
    torch.testing.assert_close(forced, lps, atol=1e-4, rtol=0)
    # only the prefix learns
    loss = model(input_ids=ids).logits[:, -1].logsumexp(-1).sum()
    loss.backward()
    assert pre.v.grad.abs().sum() > 0 and pre.gate.grad.abs().sum() > 0
    assert all(p.grad is None for p in model.parameters())
    pre.detach()
    assert F.scaled_dot_product_attention is _ORIGINAL_SDPA
    with torch.no_grad():
        assert torch.equal(model(input_ids=ids).logits, frozen)


def test_ungated_prefix_with_zero_values_is_not_exactly_the_frozen_model():
    """Eq. 8 with V = 0: the prefix keys take a share of every query's attention and return zero, so the
    layer outputs shrink; measured here, with padding (a boolean mask) as well."""
    import torch

    from robosteer.vla.prefix import AttentionPrefix

    model, ids = _llama(), _ids()
    mask = torch.ones_like(ids)
    mask[0, :3] = 0  # a left-padded row: the masked path of SDPA
    with torch.no_grad():
        frozen = model(input_ids=ids, attention_mask=mask).logits
    pre = AttentionPrefix.for_model(model, n_prefix=4).attach(model)
    try:
        pre.init_keys(model, input_ids=ids[1:2])
        with torch.no_grad():
            shifted = model(input_ids=ids, attention_mask=mask).logits
        assert 1e-4 < (shifted - frozen).abs().max() < 10
        assert torch.isfinite(shifted).all()
    finally:
        pre.detach()


def test_prefix_refuses_another_model_size_and_eager_attention():
    from transformers import LlamaConfig, LlamaForCausalLM

    from robosteer.vla.prefix import AttentionPrefix

    model = _llama()
    with pytest.raises(RobosteerError, match="another model size"):
        AttentionPrefix(n_layers=3, n_kv=2, n_prefix=4, d_h=8).attach(model)
    eager = LlamaForCausalLM(LlamaConfig(vocab_size=300, hidden_size=32, intermediate_size=64, num_hidden_layers=2,
                                         num_attention_heads=4, num_key_value_heads=2, attn_implementation="eager"))
    with pytest.raises(RobosteerError, match="attn_implementation='sdpa'"):
        AttentionPrefix.for_model(eager, n_prefix=4).attach(eager)


# ---------------------------------------------------------------- the initial-state variance diagnostic


def test_variance_split_on_hand_computed_cases():
    from robosteer.vla.diagnostic import variance_split

    # states that decide everything: all of the variance is the state's
    v = variance_split({"a": [1, 1, 1, 1], "b": [0, 0, 0, 0]})
    assert v["mean"] == 0.5 and v["explained"] == pytest.approx(1.0) and v["icc"] == pytest.approx(1.0)
    # identical states: none of it; the ANOVA estimator goes negative (MSB 0, MSW 1/3: -1/3)
    v = variance_split({"a": [1, 0, 1, 0], "b": [1, 0, 1, 0]})
    assert v["explained"] == 0.0 and v["icc"] == pytest.approx(-1 / 3)
    # 0.75 and 0.25: Var(p) / (pbar (1 - pbar)) = 0.0625 / 0.25; MSB 0.5, MSW 0.25: ICC 0.25 / 1.25
    v = variance_split({"a": [1, 1, 1, 0], "b": [1, 0, 0, 0]})
    assert v["explained"] == pytest.approx(0.25) and v["icc"] == pytest.approx(0.2)


def test_per_state_rows_are_sorted_with_wilson_intervals():
    from robosteer.eval.stats import wilson
    from robosteer.vla.diagnostic import per_state

    rows = per_state({7: [True] * 8 + [False] * 2, 3: [False] * 10, 11: [True] * 5 + [False] * 5})
    assert [r["state"] for r in rows] == [3, 11, 7] and [r["rate"] for r in rows] == [0.0, 0.5, 0.8]
    assert rows[2]["ci95"] == list(wilson(8, 10)) and rows[0]["trials"] == 10


def test_batch_spread_by_chance_alone():
    from robosteer.vla.diagnostic import batch_spread

    # one rollout on a state that always fails or always succeeds: the batch rate is 0 or 1, std 0.5
    got = batch_spread([0.0, 1.0], n_rollouts=1)
    assert got["std"] == pytest.approx(0.5) and got["p05"] == 0.0 and got["p95"] == 1.0
    # per-state rates spread 0-0.8 as in the paper's task 3: 8 rollouts swing by tens of points
    rates = list(np.linspace(0.0, 0.8, 50))
    got = batch_spread(rates, n_rollouts=8, draws=40_000)
    exact = np.sqrt((np.mean([p * (1 - p) for p in rates]) + np.var(rates)) / 8)
    assert got["std"] == pytest.approx(exact) and got["range90"] >= 0.5
    assert got["simulated_std"] == pytest.approx(exact, rel=0.03)  # the simulation agrees with the formula
