import numpy as np
import pytest
import torch

from robosteer.planners import make_planner, parse_output
from robosteer.planners.base import PlannerRequest
from robosteer.planners.tiny import TinyConfig, TinyPlanner
from robosteer.rollout import rollout

SMALL = dict(d_model=32, n_layers=2, n_heads=2, max_new_tokens=24)


def _requests(n=5):
    """Real decision-point requests from oracle episodes, of varied window / buffer lengths."""
    captured: list[PlannerRequest] = []

    class Capture:
        name, grounded = "capture", True

        def generate(self, reqs, sample=False, temperature=1.0):
            captured.extend(reqs)
            return make_planner("oracle").generate(reqs)

    rollout("ButtonUnmaskSwap", list(range(20260601, 20260601 + n)), Capture())
    rollout("VideoUnmask", [20260601], Capture())
    assert len({len(r.window) for r in captured} | {len(r.keyframes) for r in captured}) > 1
    return captured


@pytest.fixture(scope="module")
def reqs():
    return _requests()


def test_batched_generate_equals_one_by_one(reqs):
    p = TinyPlanner(TinyConfig(**SMALL, seed=3))
    batched = p.generate(reqs)
    for r, b in zip(reqs, batched):
        single = p.generate([r])[0]
        assert single.token_ids == b.token_ids
        np.testing.assert_allclose(single.logprobs, b.logprobs, rtol=0, atol=1e-5)


def test_sampled_batched_equals_one_by_one_with_per_request_seeds(reqs):
    p = TinyPlanner(TinyConfig(**SMALL, seed=4))
    seeds = list(range(100, 100 + len(reqs)))
    batched = p.generate(reqs, sample=True, temperature=1.3, seeds=seeds)
    for r, s, b in zip(reqs, seeds, batched):
        assert p.generate([r], sample=True, temperature=1.3, seeds=[s])[0].token_ids == b.token_ids
    again = p.generate(reqs, sample=True, temperature=1.3, seeds=seeds)
    assert [c.token_ids for c in again] == [c.token_ids for c in batched]


@pytest.mark.parametrize("sample,temp", [(False, 1.0), (True, 0.7)])
def test_logprobs_of_generated_equal_generate_logprobs(reqs, sample, temp):
    p = TinyPlanner(TinyConfig(**SMALL, seed=5))
    outs = p.generate(reqs, sample=sample, temperature=temp, seeds=list(range(len(reqs))))
    lp = p.logprobs(reqs, outs, temperature=temp if sample else 1.0)
    assert lp.requires_grad
    for i, c in enumerate(outs):
        np.testing.assert_allclose(lp[i, : len(c.token_ids)].detach().numpy(), c.logprobs, rtol=0, atol=1e-4)
        assert torch.all(lp[i, len(c.token_ids):] == 0)


def test_logprobs_have_gradients_and_reference_is_frozen(reqs):
    p = TinyPlanner(TinyConfig(**SMALL))
    ref = p.reference()
    outs = p.generate(reqs[:2])
    lp = p.logprobs(reqs[:2], outs)
    lp.sum().backward()
    assert any(q.grad is not None and q.grad.abs().sum() > 0 for q in p.trainable_parameters())
    assert ref.trainable_parameters() == []
    with torch.no_grad():
        np.testing.assert_allclose(ref.logprobs(reqs[:2], outs).numpy(), lp.detach().numpy(), atol=1e-6)


def test_trainable_vs_frozen_counts():
    full = TinyPlanner(TinyConfig(**SMALL)).parameter_counts()
    frozen_enc = TinyPlanner(TinyConfig(**SMALL, freeze_encoder=True)).parameter_counts()
    assert full["frozen"] == 0 and full["trainable"] == full["total"]
    enc = sum(p.numel() for p in TinyPlanner(TinyConfig(**SMALL)).model.encoder.parameters())
    assert frozen_enc["frozen"] == enc and frozen_enc["trainable"] == full["total"] - enc


def test_save_load_roundtrip(tmp_path, reqs):
    p = TinyPlanner(TinyConfig(**SMALL, seed=9))
    p.save(tmp_path / "ck")
    q = make_planner(f"ckpt:{tmp_path / 'ck'}")
    assert [c.token_ids for c in q.generate(reqs)] == [c.token_ids for c in p.generate(reqs)]
    assert q.cfg == p.cfg


def test_constrained_decoding_keeps_the_skeleton(reqs):
    p = TinyPlanner(TinyConfig(**dict(SMALL, max_new_tokens=40), constrained=True, seed=2))
    outs = p.generate(reqs, sample=True, temperature=2.0, seeds=list(range(len(reqs))))
    for r, c in zip(reqs, outs):
        assert c.text.startswith('{"current_subtask": "')
        kind = parse_output(c.text, len(r.window)).kind
        # numbers may be out of range or the budget may cut the list short, but the shape is never wrong
        assert kind not in ("missing_field", "bad_type")


def test_untrained_output_is_counted_not_raised():
    p = TinyPlanner(TinyConfig(**SMALL))
    res = rollout("ButtonUnmask", [20260601, 20260602], p)
    # without retries the episode ends at the first malformed output, counted by kind, and is not a success
    assert all(not r.valid and sum(r.invalid_kinds.values()) == 1 for r in res)
    assert all(r.status == "invalid" and not r.success and r.calls[-1].valid is False for r in res)


def test_checkpoints_without_the_conditioner_field_still_load(tmp_path, reqs):
    import json

    p = TinyPlanner(TinyConfig(**SMALL, text_conditioning=False, seed=1))
    p.save(tmp_path / "old")
    meta = json.loads((tmp_path / "old" / "config.json").read_text())
    del meta["tiny"]["text_conditioning"]  # as written before the field existed
    (tmp_path / "old" / "config.json").write_text(json.dumps(meta))
    q = TinyPlanner.load(tmp_path / "old")
    assert q.cfg.text_conditioning is False and q.model.cond is None
    assert [c.token_ids for c in q.generate(reqs[:2])] == [c.token_ids for c in p.generate(reqs[:2])]


def test_duplicate_requests_share_one_memory_and_score_the_same(reqs, monkeypatch):
    """The K episodes of an RL group send identical first calls: the memory is built once per distinct request
    (equal frames are found by their pixels, not by object identity), and log-probabilities and gradients
    are those of building it for every copy."""
    import copy

    p = TinyPlanner(TinyConfig(**SMALL))
    batch = [reqs[0], copy.deepcopy(reqs[0]), reqs[1], copy.deepcopy(reqs[0]), reqs[2], copy.deepcopy(reqs[1])]
    reps, inverse = p._distinct(batch)
    assert reps == [0, 2, 4] and inverse == [0, 0, 1, 0, 2, 1]
    outs = p.generate(batch, sample=True, temperature=1.2, seeds=list(range(6)))
    p.share_memory = False  # each row its own copy of the memory: the same samples
    each = p.generate(batch, sample=True, temperature=1.2, seeds=list(range(6)))
    del p.share_memory
    assert [c.token_ids for c in each] == [c.token_ids for c in outs]
    np.testing.assert_allclose([x for c in each for x in c.logprobs], [x for c in outs for x in c.logprobs],
                               rtol=0, atol=1e-5)
    built = []
    orig = p.model.frame_memory
    monkeypatch.setattr(p.model, "frame_memory", lambda px, *a: built.append(px.shape[0]) or orig(px, *a))

    def score() -> tuple[torch.Tensor, list[torch.Tensor]]:
        p.model.zero_grad()
        lp = p.logprobs(batch, outs)
        (lp.sum() * 0.1).backward()
        return lp.detach(), [q.grad.clone() for q in p.trainable_parameters() if q.grad is not None]

    lp_shared, g_shared = score()
    assert built == [3]  # three distinct requests, one memory each
    monkeypatch.setattr(p, "_distinct", lambda rs: (list(range(len(rs))), list(range(len(rs)))))
    lp_each, g_each = score()
    assert built == [3, 6]
    torch.testing.assert_close(lp_shared, lp_each, rtol=1e-5, atol=1e-6)
    assert len(g_shared) == len(g_each) > 0
    for a, b in zip(g_shared, g_each):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)
    # different frames are never merged: a request whose frames differ by one pixel is its own kind
    other = copy.deepcopy(reqs[0])
    f = other.window[-1]
    f.image = f.image.copy()
    f.image[0, :8] ^= 0xFF
    f._small = None
    assert p._distinct([reqs[0], other])[1] == [0, 1]


def test_frame_caches_change_no_output_and_expire_with_the_weights(monkeypatch):
    """Frame encodings, and with the frame memory frozen whole per-request frame memories, are reused across
    calls and by the learner: generate, log-probabilities and gradients equal those of a planner that
    rebuilds everything, and once the weights change nothing stale is served."""
    cfg = TinyConfig(**SMALL, seed=6)
    cached, plain = TinyPlanner(cfg).freeze("memory"), TinyPlanner(cfg).freeze("memory")
    plain.cache_frames = False
    rc, rp = _requests(), _requests()  # fresh objects: no planner has cached anything on them
    reqs = rc
    seeds = list(range(len(reqs)))
    gc = cached.generate(rc, sample=True, temperature=0.9, seeds=seeds)
    gp = plain.generate(rp, sample=True, temperature=0.9, seeds=seeds)
    assert [c.token_ids for c in gc] == [c.token_ids for c in gp]
    assert hasattr(rc[0], "_tiny_mem") and hasattr(rc[0].window[-1], "_tiny_patch")
    assert not hasattr(rp[0], "_tiny_mem") and not hasattr(rp[0].window[-1], "_tiny_patch")
    rows = []
    orig = cached.model.frame_memory
    monkeypatch.setattr(cached.model, "frame_memory", lambda px, *a: rows.append(px.shape[0]) or orig(px, *a))
    lps = []
    for p, r, g in ((cached, rc, gc), (plain, rp, gp)):
        p.model.zero_grad()
        lp = p.logprobs(r, g, temperature=0.9)
        (lp.sum() * 0.1).backward()
        lps.append((lp.detach(), [q.grad.clone() for q in p.trainable_parameters()]))
    assert rows == []  # the learner's pass built no frame memory: every request kept its own
    torch.testing.assert_close(lps[0][0], lps[1][0], rtol=1e-5, atol=1e-5)
    for a, b in zip(lps[0][1], lps[1][1]):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)
    # the weights change (an optimizer step moves them in place): the caches are not served again
    for p in (cached, plain):
        with torch.no_grad():
            p.model.encoder.net[0].weight.mul_(1.5)
            p.model.temporal.qkv.weight.mul_(0.5)
    again_c = cached.generate(rc)
    again_p = plain.generate(rp)
    assert [c.token_ids for c in again_c] == [c.token_ids for c in again_p]
    np.testing.assert_allclose([x for c in again_c for x in c.logprobs], [x for c in again_p for x in c.logprobs],
                               rtol=0, atol=1e-5)
    assert rows  # rebuilt
    ref = cached.reference()  # a copy of the weights is its own cache owner
    assert ref._token is not cached._token


@pytest.mark.parametrize("mode", ["greedy", "seeded", "unseeded", "constrained"])
def test_fast_decode_loop_gives_the_plain_loops_tokens_and_logprobs(reqs, mode):
    """The fast decode loop (grammar-forced drafts checked against the model's own samples, caches written in
    place, ended rows leaving the batch) against the plain loop: the same tokens, log-probabilities within
    float tolerance, on a batch mixing distinct and duplicated requests whose outputs end at different lengths
    (a random model, whose drafts are mostly refused, and the constrained one, whose drafts always hold)."""
    import copy

    from robosteer.planners.tokenizer import EOS

    p = TinyPlanner(TinyConfig(**SMALL, seed=9, constrained=mode == "constrained"))
    with torch.no_grad():  # an end token likely at some steps and not others: outputs of many lengths
        p.model.head.weight[EOS] = torch.randn(p.cfg.d_model, generator=torch.Generator().manual_seed(2)) * 3.0
    batch = [reqs[0], copy.deepcopy(reqs[0])] + list(reqs) + [copy.deepcopy(reqs[1])] * 3
    kw = {"sample": mode != "greedy", "temperature": 1.4}
    if mode in ("seeded", "constrained"):
        kw["seeds"] = list(range(30, 30 + len(batch)))
    out = {}
    for fast in (False, True):
        p.fast_decode = fast
        p._gen.manual_seed(11)
        out[fast] = p.generate(batch, **kw)
    del p.fast_decode
    plain, fast = out[False], out[True]
    lengths = sorted(len(c.token_ids) for c in plain)
    assert lengths[0] < lengths[len(lengths) // 2] < lengths[-1] or mode == "greedy"  # rows left the batch
    assert [c.token_ids for c in fast] == [c.token_ids for c in plain]
    assert [c.text for c in fast] == [c.text for c in plain]
    np.testing.assert_allclose([x for c in fast for x in c.logprobs], [x for c in plain for x in c.logprobs],
                               rtol=0, atol=1e-4)  # several tokens a pass: other float sums, same values


def test_grammar_drafts_are_the_forced_tokens_only():
    from robosteer.planners.grammar import OutputGrammar
    from robosteer.planners.tokenizer import EOS, SKELETON, Tokenizer

    tok = Tokenizer()
    g = OutputGrammar(tok)
    st = g.start()
    assert g.forced(st) == [tok.ids[SKELETON[0]]]  # the opening is forced; the verb after it is a choice
    for piece in (SKELETON[0], "pick", " container"):
        st = g.advance(st, tok.ids[piece])
    assert g.forced(st) == [tok.ids[" at"], tok.ids[" <"]]  # the first digit is a choice
    assert g.forced(st, most=1) == [tok.ids[" at"]]
    end = g.advance(st, EOS)  # off the grammar: only the end is left
    assert g.forced(end) == [EOS]
