"""The hf backend on tiny random-weight Qwen2.5-VL / Qwen3-VL checkpoints built here and loaded back through
``from_pretrained`` (no download)."""

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

pytest.importorskip("transformers")
pytest.importorskip("peft")

from robosteer.envs.memtable.env import Frame  # noqa: E402
from robosteer.errors import RobosteerError  # noqa: E402
from robosteer.planners.base import PlannerRequest, load_planner, make_planner  # noqa: E402
from robosteer.planners.contract import INVALID_KINDS  # noqa: E402
from robosteer.planners.hf import FrameProcessor, HFConfig, HFPlanner  # noqa: E402
from robosteer.planners.hf.tiny import build_tiny_model, preprocessor_config  # noqa: E402

ARCHS = ("qwen2.5-vl", "qwen3-vl")


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    root = tmp_path_factory.mktemp("hf")
    return {a: build_tiny_model(root / a, a) for a in ARCHS}


def _planner(path, **kw) -> HFPlanner:
    kw.setdefault("image_size", 64)
    kw.setdefault("max_new_tokens", 16)
    return HFPlanner(HFConfig(model=str(path), **kw))


def _perturb(pl: HFPlanner, seed: int = 0, std: float = 0.05) -> None:
    """Give the fresh adapter (B = 0) an effect, as training would."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for n, p in pl.model.named_parameters():
            if "lora_B" in n and ".default" in n:
                p.copy_(torch.randn(p.shape, generator=g) * std)


def _requests(n: int = 3, seed: int = 0) -> list[PlannerRequest]:
    rng = np.random.default_rng(seed)

    def frame(i):
        return Frame(i, 5 * i, rng.integers(0, 256, (256, 256, 3), dtype=np.uint8), False, False)

    shapes = [(0, 2), (2, 3), (1, 1), (3, 8)]
    return [PlannerRequest("ButtonUnmask", "pick up the red cube" + " now" * i, [frame(k) for k in range(nk)],
                           [frame(k) for k in range(nw)], seed, i) for i, (nk, nw) in enumerate(shapes[:n])]


def test_frame_processor_matches_transformers_image_processor():
    mod = pytest.importorskip("transformers.models.qwen2_vl.image_processing_pil_qwen2_vl")
    img = np.random.default_rng(0).integers(0, 256, (256, 256, 3), dtype=np.uint8)
    for arch in ARCHS:
        pp = preprocessor_config(arch)
        for side in (64, 256):
            mine, grid = FrameProcessor(pp, side)(img)
            cap = side * side
            size = pp.get("size") or {"shortest_edge": pp["min_pixels"], "longest_edge": pp["max_pixels"]}
            ref = mod.Qwen2VLImageProcessorPil(
                patch_size=pp["patch_size"], merge_size=pp["merge_size"], image_mean=pp["image_mean"],
                image_std=pp["image_std"], size={"shortest_edge": min(size["shortest_edge"], cap),
                                                 "longest_edge": min(size["longest_edge"], cap)})
            out = ref(images=[img], return_tensors="np")
            assert tuple(out["image_grid_thw"][0]) == grid
            np.testing.assert_allclose(mine, out["pixel_values"], atol=1e-5)
    # 256 px frames on Qwen3-VL: 16x16 patches -> 64 tokens a frame (16 frames ~ 1,000 visual tokens)
    assert FrameProcessor(preprocessor_config("qwen3-vl"), 256).tokens(256, 256) == 64


@pytest.mark.parametrize("arch", ARCHS)
def test_batched_generate_equals_alone_and_logprobs_match_recomputation(models, arch):
    pl = _planner(models[arch])
    _perturb(pl)
    reqs = _requests(4)
    for sample in (False, True):
        seeds = [11, 12, 13, 14]
        batched = pl.generate(reqs, sample=sample, seeds=seeds)
        alone = [pl.generate([r], sample=sample, seeds=[s])[0] for r, s in zip(reqs, seeds)]
        assert [c.token_ids for c in batched] == [c.token_ids for c in alone]
        assert all(len(c.token_ids) == len(c.logprobs) > 0 for c in batched)
        lp = pl.logprobs(reqs, batched).detach()
        for i, c in enumerate(batched):
            np.testing.assert_allclose(lp[i, : len(c.token_ids)].numpy(), c.logprobs, atol=1e-4)
            assert float(lp[i, len(c.token_ids):].abs().sum()) == 0.0
    assert pl.image_token_id not in {t for c in batched for t in c.token_ids}  # placeholders never emitted


@pytest.mark.parametrize("arch", ARCHS)
def test_vision_cache_gives_the_embeddings_a_fresh_pass_computes(models, arch):
    cached = _planner(models[arch])
    plain = _planner(models[arch], vision_cache=0)
    assert cached.vision_cache is not None and plain.vision_cache is None
    _perturb(cached), _perturb(plain)
    reqs = _requests(4, seed=4)
    a = cached.generate(reqs, sample=True, seeds=[1, 2, 3, 4])
    misses = cached.vision_cache.misses
    assert misses == sum(len(r.keyframes) + len(r.window) for r in reqs) and cached.vision_cache.hits == 0
    b = plain.generate(reqs, sample=True, seeds=[1, 2, 3, 4])
    assert [c.token_ids for c in a] == [c.token_ids for c in b]
    # frames already encoded never leave the host again: the next batch carries no pixels
    inp, _ = cached._batch(reqs)
    assert inp["pixel_values"].shape[0] == 0 and inp["image_grid_thw"].shape[0] == misses
    assert plain._batch(reqs)[0]["pixel_values"].shape[0] > 0
    # the second pass over the same frames runs no image through the tower
    lp_cached = cached.logprobs(reqs, a).detach()
    assert cached.vision_cache.misses == misses and cached.vision_cache.hits == misses
    np.testing.assert_allclose(lp_cached.numpy(), plain.logprobs(reqs, a).detach().numpy(), atol=1e-5)
    # a later decision shares all but its newest frame with the last one: one image encoded
    nxt = PlannerRequest(reqs[3].task, reqs[3].instruction, reqs[3].keyframes,
                         reqs[3].window[1:] + [Frame(99, 99, np.zeros((256, 256, 3), np.uint8), False, False)], 0, 1)
    cached.generate([nxt])
    assert cached.vision_cache.misses == misses + 1
    # no cache where the tower itself trains
    assert _planner(models[arch], freeze_vision=False).vision_cache is None


def test_retired_settings_load_at_their_old_defaults_and_are_refused_otherwise():
    """``cache`` and ``forced_prefix`` lost to the decode loop in measurements and are gone: checkpoints that
    saved them at their defaults still load; asking for the old behaviour is one clear error."""
    cfg = HFConfig.from_dict({"model": "x", "cache": "dynamic", "forced_prefix": False})
    assert not hasattr(cfg, "cache") and not hasattr(cfg, "forced_prefix")
    with pytest.raises(RobosteerError, match="'cache' no longer exists"):
        HFConfig.from_dict({"model": "x", "cache": "static"})
    with pytest.raises(RobosteerError, match="'forced_prefix' no longer exists"):
        HFConfig.from_dict({"model": "x", "forced_prefix": True})


@pytest.mark.parametrize("arch", ARCHS)
def test_shared_prefix_sampling_equals_separate_prefills(models, arch):
    shared = _planner(models[arch])
    plain = _planner(models[arch], share_prefix=False)
    _perturb(shared), _perturb(plain)
    reqs = _requests(3, seed=8)
    group = [reqs[0]] * 4 + [reqs[1]] + [reqs[2]] * 3  # two groups and a loner, as GRPO's first calls
    seeds = list(range(100, 108))
    a = shared.generate(group, sample=True, seeds=seeds)
    b = plain.generate(group, sample=True, seeds=seeds)
    assert [c.token_ids for c in a] == [c.token_ids for c in b]
    assert len({tuple(c.token_ids) for c in a[:4]}) > 1  # the group members still sample differently
    for x, y in zip(a, b):
        np.testing.assert_allclose(x.logprobs, y.logprobs, atol=1e-4)
    # and the recomputation used by the losses agrees with what was sampled
    lp = shared.logprobs(group, a).detach()
    for i, c in enumerate(a):
        np.testing.assert_allclose(lp[i, : len(c.token_ids)].numpy(), c.logprobs, atol=1e-4)


def test_decode_loop_keeps_earlier_shapes_and_replays_them(models):
    """A rollout's calls cycle through a few batch buckets and prompt lengths: the decode loop keeps each
    shape's static buffers (and CUDA graph) and reuses them, a longer one for a shorter prompt within its
    slack; outputs stay generate's; a byte budget of 0 keeps only the current call's; a gradient pass frees
    them all."""
    hf, pl = _planner(models["qwen3-vl"]), _planner(models["qwen3-vl"], decode="graph")
    _perturb(hf), _perturb(pl)
    reqs = _requests(4, seed=5)
    calls = [reqs, [reqs[3], reqs[1]], [reqs[0], reqs[2]], reqs, [reqs[3], reqs[1]], reqs[:1]]
    for batch in calls:
        assert [c.token_ids for c in pl.generate(batch)] == [c.token_ids for c in hf.generate(batch)]
    loop = pl._loop
    built = loop.allocations
    for batch in calls[:3]:  # every shape seen before: nothing new built
        assert [c.token_ids for c in pl.generate(batch)] == [c.token_ids for c in hf.generate(batch)]
    assert loop.allocations == built and 1 < len(loop._states) <= built < len(calls)
    cpu = torch.device("cpu")
    a = loop._buffers(2, 256, torch.float32, cpu, ("x",))
    assert loop._buffers(2, 200, torch.float32, cpu, ("x",)) is a  # within a quarter: the longer one serves
    assert loop._buffers(2, 128, torch.float32, cpu, ("x",)) is not a  # 128 slots more than needed: too long
    assert loop._buffers(4, 256, torch.float32, cpu, ("x",)) is not a  # other rows
    assert loop._buffers(2, 256, torch.float32, cpu, ("y",)) is not a  # other adapter state or weights
    pl.cfg.decode_cache_gib = 0.0
    assert [c.token_ids for c in pl.generate(reqs)] == [c.token_ids for c in hf.generate(reqs)]
    assert len(loop._states) == 1
    pl.cfg.decode_cache_gib = 16.0
    pl.generate(calls[1])
    assert len(loop._states) == 2
    pl.logprobs(reqs, pl.generate(reqs)).sum().backward()
    assert loop._state is None and not loop._states
    with pytest.raises(RobosteerError, match="decode_cache_gib"):
        HFConfig.from_dict({"model": "x", "decode_cache_gib": -1})


@pytest.mark.parametrize("arch", ARCHS)
def test_graph_decode_loop_decodes_what_generate_does(models, arch):
    """robosteer's static-cache decode loop (a CUDA graph on CUDA, the same step eagerly here) against
    transformers' generate: left-padded batches, greedy and seeded sampling, groups sharing a prefill."""
    hf, loop = _planner(models[arch]), _planner(models[arch], decode="graph")
    _perturb(hf), _perturb(loop)
    reqs = _requests(4, seed=3)
    for batch in (reqs, [reqs[0]] * 3 + [reqs[3]] * 2 + [reqs[1]]):
        seeds = list(range(40, 40 + len(batch)))
        for sample in (False, True):
            a = hf.generate(batch, sample=sample, seeds=seeds)
            b = loop.generate(batch, sample=sample, seeds=seeds)
            assert [c.token_ids for c in a] == [c.token_ids for c in b]
            assert all(len(c.token_ids) > 1 for c in b)
            np.testing.assert_allclose(np.concatenate([c.logprobs for c in a]),
                                       np.concatenate([c.logprobs for c in b]), atol=1e-4)
    # a batch of another shape reuses nothing stale; the adapter switched off changes the outputs as it should
    one = loop.generate(reqs[2:3])
    assert one[0].token_ids == hf.generate(reqs[2:3])[0].token_ids
    # batches pad to a bucket (6 -> 8 above, 3 -> 4 here): the padding rows never reach the outputs
    from robosteer.planners.hf.decode import batch_bucket

    assert [batch_bucket(n) for n in (1, 3, 5, 9, 57, 64, 65)] == [1, 4, 8, 16, 64, 64, 128]
    three = loop.generate(reqs[1:4], sample=True, seeds=[7, 8, 9])
    assert loop._loop._state["tok"].shape[0] == 4
    assert [c.token_ids for c in three] == [c.token_ids for c in hf.generate(reqs[1:4], sample=True, seeds=[7, 8, 9])]
    with loop.adapter(None), hf.adapter(None):
        off = loop.generate(reqs)
        assert [c.token_ids for c in off] == [c.token_ids for c in hf.generate(reqs)]
    # a gradient pass frees the decode buffers; the next call rebuilds them and still decodes the same
    comps = loop.generate(reqs)
    # the perturbed adapter, switched back on, changes what the model emits (the graph kept no adapter-off state)
    assert [c.token_ids for c in comps] != [c.token_ids for c in off]
    assert [c.token_ids for c in comps] == [c.token_ids for c in hf.generate(reqs)]
    assert loop._loop._state is not None
    loop.logprobs(reqs, comps).sum().backward()
    assert loop._loop._state is None
    assert [c.token_ids for c in loop.generate(reqs)] == [c.token_ids for c in hf.generate(reqs)]
    with pytest.raises(RobosteerError, match="hf decode"):
        HFConfig.from_dict({"model": "x", "decode": "vllm"})


def test_compiled_blocks_prefill_decodes_the_same_and_restores_the_modules(models):
    """compile_blocks swaps every decoder layer's and vision block's forward for a torch.compile'd one during
    the prefill only (dynamo tracing with the eager backend here: the swap, the guards, the restore)."""
    arch = "qwen3-vl"
    ref, comp = _planner(models[arch], decode="graph"), _planner(models[arch], decode="graph", compile_blocks="eager")
    _perturb(ref), _perturb(comp)
    reqs = _requests(3, seed=5)
    for batch in (reqs, reqs[:1] * 2 + reqs[2:]):  # two prompt lengths: dynamic shapes, no stale graph
        a, b = ref.generate(batch), comp.generate(batch)
        assert [c.token_ids for c in a] == [c.token_ids for c in b]
        np.testing.assert_allclose(np.concatenate([c.logprobs for c in a]),
                                   np.concatenate([c.logprobs for c in b]), atol=1e-4)
    blocks = comp._compiled_pairs
    assert len(blocks) >= 4 and all("forward" not in blk.__dict__ for blk, *_ in blocks)  # eager again outside
    with pytest.raises(RobosteerError, match="compile_blocks"):
        HFConfig.from_dict({"model": "x", "compile_blocks": "tensorrt"})


def test_compiled_decode_step_decodes_the_same_and_restores_the_layers(models):
    """compile_decode runs the decode step's decoder layers through torch.compile'd forwards of their own
    (static shapes; dynamo tracing with the eager backend here) only while a step runs or is captured: same
    tokens and log-probabilities, greedy and sampled, over two batch buckets; eager layers outside."""
    arch = "qwen3-vl"
    ref = _planner(models[arch], decode="graph")
    comp = _planner(models[arch], decode="graph", compile_decode="eager")
    _perturb(ref), _perturb(comp)
    reqs = _requests(3, seed=6)
    for batch in (reqs, reqs[1:]):
        for sample in (False, True):
            seeds = list(range(10, 10 + len(batch)))
            a, b = ref.generate(batch, sample=sample, seeds=seeds), comp.generate(batch, sample=sample, seeds=seeds)
            assert [c.token_ids for c in a] == [c.token_ids for c in b]
            np.testing.assert_allclose(np.concatenate([c.logprobs for c in a]),
                                       np.concatenate([c.logprobs for c in b]), atol=1e-4)
    layers = comp._decode_pairs
    assert len(layers) == len(comp.model.base_model.model.model.language_model.layers)
    assert all("forward" not in layer.__dict__ for layer, *_ in layers)  # eager again outside a step
    assert comp.logprobs(reqs, comp.generate(reqs)).shape[0] == 3  # the learner's pass runs the eager layers
    # the setting is part of a kept state's key: switching it never replays a step made under the other one
    loop = ref._decode_loop()
    a0 = loop.allocations
    before = [c.token_ids for c in ref.generate(reqs)]
    assert loop.allocations == a0  # the same shape and setting: the kept state is reused
    ref.cfg.compile_decode = "eager"
    assert [c.token_ids for c in ref.generate(reqs)] == before
    assert loop.allocations == a0 + 1 and loop.variant == ("eager",)
    with pytest.raises(RobosteerError, match="compile_decode"):
        HFConfig.from_dict({"model": "x", "compile_decode": "tvm"})


def test_grouped_query_decode_attention_equals_repeated_kv():
    """One query position: query heads laid out as their KV group's rows == transformers' repeat_kv + SDPA."""
    from transformers.modeling_utils import ALL_ATTENTION_FUNCTIONS

    from robosteer.planners.hf.decode import gqa_decode_attention

    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(3, 8, 1, 16, generator=g), torch.randn(3, 2, 10, 16, generator=g),
               torch.randn(3, 2, 10, 16, generator=g))
    mask = torch.zeros(3, 1, 1, 10)
    mask[0, ..., :4] = torch.finfo(torch.float32).min  # a left-padded row
    mod = torch.nn.Module()
    mod.num_key_value_groups, mod.is_causal, mod.training = 4, True, False
    ref, _ = ALL_ATTENTION_FUNCTIONS["sdpa"](mod, q, k, v, mask, scaling=0.25)
    with gqa_decode_attention():
        got, _ = ALL_ATTENTION_FUNCTIONS["sdpa"](mod, q, k, v, mask, scaling=0.25)
    assert got.shape == ref.shape == (3, 1, 8, 16)
    torch.testing.assert_close(got, ref)
    assert ALL_ATTENTION_FUNCTIONS["sdpa"].__name__ != "attention"  # restored


@pytest.mark.parametrize("arch", ARCHS)
def test_batched_vision_attention_equals_the_per_frame_loop(models, arch):
    loop, batched = _planner(models[arch], vision_attention="hf"), _planner(models[arch])
    visual = batched.model.base_model.model.model.visual
    assert sum("_robosteer_orig_forward" in m.__dict__ for m in visual.modules()) > 0
    assert not any("_robosteer_orig_forward" in m.__dict__ for m in loop.model.base_model.model.model.visual.modules())
    _perturb(loop), _perturb(batched)
    reqs = _requests(4, seed=5)
    a, b = loop.generate(reqs), batched.generate(reqs)
    assert [c.token_ids for c in a] == [c.token_ids for c in b]
    torch.testing.assert_close(batched.logprobs(reqs, a), loop.logprobs(reqs, a), atol=1e-5, rtol=1e-5)
    with pytest.raises(RobosteerError, match="vision_attention"):
        HFConfig.from_dict({"model": "x", "vision_attention": "flash"})


def test_original_vision_attention_is_restorable(models):
    from robosteer.planners.hf.vision import original_vision_attention

    pl = _planner(models["qwen3-vl"])
    visual = pl.model.base_model.model.model.visual
    mods = [m for m in visual.modules() if "_robosteer_orig_forward" in m.__dict__]
    with original_vision_attention(visual):
        assert all(m.forward == m._robosteer_orig_forward for m in mods)
    assert all(m.forward.__func__.__name__ == "_batched_forward" for m in mods)


@pytest.mark.parametrize("arch", ARCHS)
def test_right_padded_maskless_prefill_decodes_what_the_left_padded_one_does(models, arch):
    """padding=right: prompts of different lengths start at slot 0 of their row, padding after them, and
    the prefill runs with no mask (causal only); the decode loop then masks the pad slots. Same tokens and
    log-probabilities as the left-padded prefill under its mask, greedy, sampled and with shared groups."""
    left = _planner(models[arch], decode="graph")
    right = _planner(models[arch], decode="graph", padding="right")
    _perturb(left), _perturb(right)
    reqs = _requests(4, seed=9)
    assert len({len(left._encode(r)[0]) for r in reqs}) == 4  # four prompt lengths: real padding
    for batch in (reqs, [reqs[1]] * 3 + [reqs[3]] * 2 + [reqs[0]]):
        seeds = list(range(70, 70 + len(batch)))
        for sample in (False, True):
            a = left.generate(batch, sample=sample, seeds=seeds)
            b = right.generate(batch, sample=sample, seeds=seeds)
            assert [c.token_ids for c in a] == [c.token_ids for c in b]
            assert all(len(c.token_ids) > 1 for c in b)
            np.testing.assert_allclose(np.concatenate([c.logprobs for c in a]),
                                       np.concatenate([c.logprobs for c in b]), atol=1e-4)
    # the prefix mask marks each prompt's slots from 0, the width rounds up to 64
    inputs, _, prefix, _ = right._prefill(reqs, list(range(4)), "right")
    lengths = inputs["attention_mask"].sum(1) - 1
    assert prefix.shape[1] % 64 == 0 and prefix.sum(1).tolist() == lengths.tolist()
    assert all(bool(prefix[i, : int(n)].all()) for i, n in enumerate(lengths))
    with pytest.raises(RobosteerError, match="padding"):
        HFConfig.from_dict({"model": "x", "padding": "middle"})


def test_bfloat16_rollout_adapter_is_a_refreshed_copy(models):
    """lora_rollout_dtype=model on a bfloat16 model: sampling reads bfloat16 copies of the float32 adapter,
    refreshed every call (a changed adapter is seen at once), and leaves the float32 weights in place."""
    pl = _planner(models["qwen3-vl"], decode="graph", dtype="bfloat16", lora_rollout_dtype="model")
    _perturb(pl, seed=1, std=0.2)
    lora = {n: q for n, q in pl.model.named_parameters() if "lora_" in n}
    assert {q.dtype for q in lora.values()} == {torch.float32}  # peft keeps the adapter in float32
    before = {n: q.detach().clone() for n, q in lora.items()}
    reqs = _requests(3, seed=2)
    comps = pl.generate(reqs, sample=True, seeds=[1, 2, 3])
    assert all(q.dtype == torch.float32 and torch.equal(q, before[n]) for n, q in lora.items())
    assert all(q._rollout_copy.dtype == torch.bfloat16 for q in lora.values())

    def gap(cs):  # recorded log-probs against the learner's recomputation (float32 adapter)
        lp = pl.logprobs(reqs, cs).detach().float()
        return max(float(np.abs(lp[i, : len(c.token_ids)].numpy() - np.array(c.logprobs)).max())
                   for i, c in enumerate(cs))

    assert gap(comps) < 0.15  # bfloat16 rounding only
    _perturb(pl, seed=7, std=0.2)  # as an optimizer step would change the adapter
    assert gap(pl.generate(reqs, sample=True, seeds=[1, 2, 3])) < 0.15  # the copy followed the change
    with pytest.raises(RobosteerError, match="lora_rollout_dtype"):
        HFConfig.from_dict({"model": "x", "lora_rollout_dtype": "int8"})


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_merged_rollout_adapter_matches_the_adapter_and_puts_everything_back(models, dtype):
    """lora_rollout_dtype=merged: sampling reads W + s*B@A copies with the adapter branch off. In float32 the
    tokens and log-probabilities are the unmerged planner's; in bfloat16 they stay within bfloat16 rounding of
    the learner's float32-adapter recomputation. The base weights and adapter flags come back untouched, and a
    changed adapter is merged again on the next call (decode graph keyed by the weights' storage)."""
    pl = _planner(models["qwen3-vl"], decode="graph", dtype=dtype, lora_rollout_dtype="merged")
    ref = _planner(models["qwen3-vl"], decode="graph", dtype=dtype)
    for p in (pl, ref):
        _perturb(p, seed=1, std=0.2)
    layers = [m for m in pl.model.modules() if hasattr(m, "lora_A") and hasattr(m, "base_layer")]
    assert layers
    bases = {id(m): m.base_layer.weight.detach().clone() for m in layers}
    reqs = _requests(3, seed=2)

    def gap(cs):  # recorded log-probs against the learner's recomputation (the adapter, unmerged)
        lp = pl.logprobs(reqs, cs).detach().float()
        return max(float(np.abs(lp[i, : len(c.token_ids)].numpy() - np.array(c.logprobs)).max())
                   for i, c in enumerate(cs))

    comps = pl.generate(reqs, sample=True, seeds=[1, 2, 3])
    assert all(torch.equal(m.base_layer.weight, bases[id(m)]) for m in layers)
    assert not any(m.disable_adapters for m in layers)
    assert all(m._rollout_merged.dtype == m.base_layer.weight.dtype for m in layers)
    if dtype == "float32":
        want = ref.generate(reqs, sample=True, seeds=[1, 2, 3])
        assert [c.token_ids for c in comps] == [c.token_ids for c in want]
        np.testing.assert_allclose(np.concatenate([c.logprobs for c in comps]),
                                   np.concatenate([c.logprobs for c in want]), atol=1e-4)
        assert gap(comps) < 1e-4
    else:
        assert gap(comps) < 0.15  # bfloat16 rounding only
    _perturb(pl, seed=7, std=0.2)  # as an optimizer step would change the adapter
    again = pl.generate(reqs, sample=True, seeds=[1, 2, 3])
    merged_key = pl._loop._state["key"]  # (read before the learner's pass below frees the decode buffers)
    assert gap(again) < (1e-4 if dtype == "float32" else 0.15)
    with pl.adapter(None):  # the reference policy (adapter off) is the base model: nothing merged into it
        base = pl.generate(reqs, sample=False)
    # both runs have every adapter branch off; only the weights' storage tells them apart, so a CUDA graph
    # captured over the merged copies is not replayed for the reference
    assert pl._loop._state["key"] != merged_key
    with ref.adapter(None):
        assert [c.token_ids for c in base] == [c.token_ids for c in ref.generate(reqs, sample=False)]


def test_equal_frames_in_separate_objects_share_the_tower_and_the_prefill(models):
    """A GRPO group's K episodes render the same first frames as separate arrays: frames are keyed by their
    pixels, so the tower encodes each content once and the K identical prompts share one prefill; a one-pixel
    change is a new frame."""
    from dataclasses import replace

    pl = _planner(models["qwen3-vl"], decode="graph")
    _perturb(pl)
    base = _requests(2, seed=6)[1]

    def copy(r):  # the same pixels in new frame objects, as another env instance renders them
        fresh = lambda f: replace(f, image=f.image.copy())  # noqa: E731
        return replace(r, keyframes=[fresh(f) for f in r.keyframes], window=[fresh(f) for f in r.window])

    group = [copy(base) for _ in range(4)]
    assert len({id(r.window[0]) for r in group}) == 4
    assert len(set(pl._distinct(group, share=True))) == 1
    n_frames = len(base.keyframes) + len(base.window)
    inp, _ = pl._batch(group)
    assert inp["pixel_values"].shape[0] == n_frames * pl.frames.tokens(64, 64) * pl.frames.merge ** 2
    pl.vision_cache.clear()
    a = pl.generate(group, sample=True, seeds=[5, 6, 7, 8])
    assert pl.vision_cache.misses == n_frames  # once per content, not once per object
    alone = _planner(models["qwen3-vl"], decode="graph", share_prefix=False, vision_cache=0)
    _perturb(alone)
    b = alone.generate(group, sample=True, seeds=[5, 6, 7, 8])
    assert [c.token_ids for c in a] == [c.token_ids for c in b]
    np.testing.assert_allclose(np.concatenate([c.logprobs for c in a]), np.concatenate([c.logprobs for c in b]),
                               atol=1e-4)
    changed = copy(base)
    changed.window[-1].image[0, 0, 0] ^= 1
    assert len(set(pl._distinct(group + [changed], share=True))) == 2


@pytest.mark.parametrize("arch", ARCHS)
def test_cached_rope_positions_equal_the_models_batch_positions(models, arch):
    """The per-layout M-RoPE positions (computed once per prompt layout on the CPU) equal what the model's
    get_rope_index gives the left-padded batch, row by row, and the last one is what the decode loop starts from."""
    pl = _planner(models[arch])
    reqs = _requests(4, seed=1)
    inputs, p = pl._batch(reqs)
    inner = pl.model.base_model.model.model
    fn = inner.get_rope_index
    import inspect

    kw = {"image_grid_thw": inputs["image_grid_thw"], "attention_mask": inputs["attention_mask"]}
    if "mm_token_type_ids" in inspect.signature(fn).parameters:
        kw["mm_token_type_ids"] = inputs["mm_token_type_ids"]
    ref, _ = fn(inputs["input_ids"], **kw)
    for i, r in enumerate(reqs):
        q = pl._positions(r)
        np.testing.assert_array_equal(q, ref[:, i, p - q.shape[1]:].numpy())
    assert [int(pl._positions(r)[0, -1]) for r in reqs] == ref[0, :, -1].tolist()
    assert bool((ref[:, :, -1] == ref[0:1, :, -1]).all())  # a text token: its three components are equal


@pytest.mark.parametrize("arch", ARCHS)
def test_right_padded_teacher_forcing_gives_the_same_logprobs_and_gradients(models, arch):
    """padding=right for scoring: each prompt + completion from slot 0, no mask, causal only. The log-
    probabilities and the LoRA gradients of a loss on them equal the left-padded, masked pass's."""
    left, right = _planner(models[arch]), _planner(models[arch], padding="right")
    _perturb(left), _perturb(right)
    reqs = _requests(4, seed=12)
    comps = left.generate(reqs, sample=True, seeds=[3, 4, 5, 6])
    comps[1] = comps[1].token_ids[:2]  # completions of different lengths
    grads = []
    for pl in (left, right):
        pl.model.zero_grad()
        lp = pl.logprobs(reqs, comps)
        (lp.sum() * 0.1).backward()
        grads.append({n: q.grad.clone() for n, q in pl.model.named_parameters() if q.requires_grad})
        if pl is left:
            ref = lp.detach()
    torch.testing.assert_close(lp.detach(), ref, atol=1e-5, rtol=1e-5)
    assert set(grads[0]) == set(grads[1]) and len(grads[0]) > 0
    for n in grads[0]:
        torch.testing.assert_close(grads[1][n], grads[0][n], atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("arch", ARCHS)
def test_prefix_cache_across_calls_decodes_the_same_and_is_dropped_when_weights_change(models, arch):
    """prefix_cache_gib keeps each prompt's prefix KV (system, task, keyframes) across calls: a rollout's next
    calls (windows slid, keyframes kept; a new keyframe; a group repeating one prompt; a prompt with no
    keyframe) prefill only their remainders on top of kept prefixes, and decode the same tokens and
    log-probabilities as without the cache, greedy and sampled. An in-place weight update drops every kept
    prefix, so the next call recomputes them and matches the updated planner."""
    ref = _planner(models[arch], decode="graph", padding="right")
    got = _planner(models[arch], decode="graph", padding="right", prefix_cache_gib=1.0)
    _perturb(ref), _perturb(got)
    rng = np.random.default_rng(3)

    def new_frame(i):
        return Frame(100 + i, 500 + i, rng.integers(0, 256, (256, 256, 3), dtype=np.uint8), False, False)

    def slid(r, i):
        return replace(r, window=r.window[1:] + [new_frame(i)], decision=r.decision + 1)

    def same(batch, sample):
        seeds = list(range(20, 20 + len(batch)))
        a, b = ref.generate(batch, sample=sample, seeds=seeds), got.generate(batch, sample=sample, seeds=seeds)
        assert [c.token_ids for c in a] == [c.token_ids for c in b]
        np.testing.assert_allclose(np.concatenate([c.logprobs for c in a]), np.concatenate([c.logprobs for c in b]),
                                   atol=1e-4)

    reqs = _requests(4, seed=7)[1:]  # recent frames and keyframes: 3 and 2, 1 and 1, 8 and 3
    reqs.append(replace(reqs[0], instruction="open the drawer", keyframes=[]))  # no keyframe: system and task
    same(reqs, False)
    store = got._prefixes
    assert store.misses == 4 and store.hits == 0 and store.tokens_reused == 0
    call2 = [slid(r, i) for i, r in enumerate(reqs)]
    same(call2, True)
    assert store.hits == 4 and store.misses == 4 and store.tokens_reused > 0
    extra_kf = replace(call2[1], keyframes=call2[1].keyframes + [new_frame(9)], decision=2)
    call3 = [slid(call2[0], 5), extra_kf, call2[2], call2[2]]  # kept, new keyframe, a group of two
    same(call3, True)
    assert store.misses == 5  # only the new keyframe's prefix was computed
    with torch.no_grad():  # as an optimizer step: in place, seen by autograd's version counters
        for pl in (ref, got):
            for n, p in pl.model.named_parameters():
                if "lora_B" in n:
                    p.mul_(1.5)
    same(call3, False)
    assert store.misses == 8  # all three distinct prefixes again: the weights they came from are gone
    assert got.logprobs(call3, got.generate(call3)).shape[0] == 4 and len(store.entries) == 0  # learning frees them
    got.clear_caches()  # what an edit through .data needs: nothing kept, frames included
    assert len(store.entries) == 0 and len(got.vision_cache.store) == 0 and not got._decode_loop()._states
    with pytest.raises(RobosteerError, match="prefix_cache_gib"):
        HFConfig.from_dict({"model": "x", "prefix_cache_gib": -1})
    with pytest.raises(RobosteerError, match="needs padding=right"):
        HFConfig.from_dict({"model": "x", "prefix_cache_gib": 1, "padding": "left"})


def test_prefix_end_and_key_rules():
    """The cacheable prefix ends at the first recent frame's vision-start token; none without a recent frame,
    when it is shorter than MIN_PREFIX or would cover every token to prefill; keys need every frame keyed and
    see token ids, frames and grids."""
    from robosteer.planners.hf.prefill import MIN_PREFIX, prefix_end, prefix_key

    vs = 7
    ids = [1] * 20 + [vs, 9, 9, 8] + [2] * 5 + [vs, 9, 9, 8] + [3] * 4  # text, keyframe, text, recent frame, text
    assert prefix_end(ids, vs, 1, len(ids) - 1) == 29  # before the second image: the first recent frame
    assert prefix_end(ids, vs, 2, len(ids) - 1) == 0  # no recent frame after two keyframes
    assert prefix_end(ids, vs, 0, len(ids) - 1) == 20  # no keyframe: the recent frames start at the first image
    assert MIN_PREFIX > 15 and prefix_end(ids[5:], vs, 0, len(ids) - 6) == 0  # 15 tokens: too short to keep
    assert prefix_end(ids, vs, 1, 29) == 0  # nothing would be left to prefill
    k = prefix_key(ids[:29], ["a"], [(1, 4, 4)])
    assert k == prefix_key(list(ids[:29]), ["a"], [(1, 4, 4)]) and len(k) == 20
    assert k != prefix_key(ids[:29], ["b"], [(1, 4, 4)]) != prefix_key(ids[:29], ["a"], [(1, 2, 8)])
    assert prefix_key(ids[:28] + [4], ["a"], [(1, 4, 4)]) != k and prefix_key(ids[:29], [None], [(1, 4, 4)]) is None


def test_kv_layers_merge_puts_each_part_in_its_rows_and_masks_the_slack():
    """A mixed call's two prefills (prompts whole; remainders over kept prefixes) become one cache: each
    part's slots at the start of its own rows, zeros after, the mask saying which slots hold tokens; the
    parts' layers are released as they are copied."""
    from robosteer.planners.hf.prefill import KVLayers

    def part(rows, w, fill):
        kv = [(torch.full((len(rows), 2, w, 3), fill + layer), torch.full((len(rows), 2, w, 3), -fill - layer))
              for layer in range(2)]
        mask = torch.ones((len(rows), w), dtype=torch.long)
        mask[0, w - 1] = 0  # a pad inside the part stays masked
        return rows, kv, mask

    a, b = part([0, 3], 4, 10.0), part([1, 2, 4], 6, 20.0)
    cache, mask = KVLayers.merged([a, b], 5)
    assert mask.shape == (5, 6) and cache.layers[1].keys.shape == (5, 2, 6, 3)
    assert mask.tolist() == [[1, 1, 1, 0, 0, 0], [1, 1, 1, 1, 1, 0], [1] * 6, [1, 1, 1, 1, 0, 0], [1] * 6]
    k, v = cache.layers[1].keys, cache.layers[1].values
    assert (k[[0, 3], :, :4] == 11).all() and (k[[0, 3], :, 4:] == 0).all() and (k[[1, 2, 4]] == 21).all()
    assert (v[[1, 2, 4]] == -21).all() and a[1] == [None, None] and b[1] == [None, None]


def test_benchmark_rollout_requests_keep_or_move_the_keyframes_as_named(models):
    """The GPU benchmark's rollout requests keep the window and keyframes in their places: a new frame keeps
    every prompt prefix (all hits), a new keyframe makes each one new (all misses); both decode the same as the
    planner without kept prefixes."""
    from robosteer.bench.hf_workload import with_new_frame, with_new_keyframe

    ref = _planner(models["qwen2.5-vl"], decode="graph", padding="right")
    got = _planner(models["qwen2.5-vl"], decode="graph", padding="right", prefix_cache_gib=1.0)
    reqs = _requests(4, seed=7)[1:]  # recent frames and keyframes: 3 and 2, 1 and 1, 8 and 3
    got.generate(reqs)
    store, n = got._prefixes, len(reqs)
    assert store.misses == n and store.hits == 0
    frame = [with_new_frame(r, k) for k, r in enumerate(reqs)]
    assert all(f.keyframes == r.keyframes and f.window[-1] is not r.window[-1] for f, r in zip(frame, reqs))
    assert [c.token_ids for c in got.generate(frame)] == [c.token_ids for c in ref.generate(frame)]
    assert store.hits == n and store.misses == n
    moved = [with_new_keyframe(f, k) for k, f in enumerate(frame)]
    assert all(len(m.keyframes) == len(f.keyframes) and m.keyframes[:-1] == f.keyframes[1:]
               for m, f in zip(moved, frame))
    assert [c.token_ids for c in got.generate(moved)] == [c.token_ids for c in ref.generate(moved)]
    assert store.hits == n and store.misses == 2 * n


def test_benchmark_cold_timing_keeps_no_prompt_prefix_and_matches_plain_hf(tmp_path):
    """The GPU benchmark's cold batch with kept prefixes on starts from none kept (a cold timing that reused
    the untimed call's prefixes would also compile the new shapes inside the timing); its float32 tokens are
    plain HF greedy's."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "b.json"
    cmd = [sys.executable, str(root / "benchmarks" / "bench_hf_planner.py"), "--arch", "tiny", "--new-tokens", "4",
           "--decode", "graph", "--padding", "right", "--batches", "4", "--prefix-cache-gib", "1",
           "--skip", "grpo_step,prefill,group", "--json", str(out)]
    subprocess.run(cmd, check=True, capture_output=True, cwd=root, timeout=300)
    got = json.loads(out.read_text())["results"]["robosteer"]["4"]
    assert got["cold_prefix_tokens_reused"] == 0
    assert got["same_tokens_as_plain"] == "4/4"
    assert got["rollout_frames_encoded"] == "4/32"  # kept prefixes: only the 8 recent frames are looked up
    bad = subprocess.run(cmd[:-2] + ["--then-prefix-cache", "1", "--json", str(out)], capture_output=True,
                         text=True, cwd=root, timeout=120)
    assert bad.returncode == 2 and "--then-prefix-cache needs --then-compile-decode" in bad.stderr


def test_benchmark_agreement_check_compares_each_fast_path_with_plain_hf(tmp_path):
    """The GPU agreement check (``bench_hf_planner.py --agreement``) on the tiny model in float32: compiled
    decode layers and kept prompt prefixes give plain HF greedy's tokens and log-probabilities on a cold call,
    a rollout call (prefixes reused) and a call with one new keyframe in 8 (one prefix computed)."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "a.json"
    cmd = [sys.executable, str(root / "benchmarks" / "bench_hf_planner.py"), "--arch", "tiny", "--new-tokens", "6",
           "--decode", "graph", "--padding", "right", "--lora-rollout-dtype", "merged", "--batches", "8",
           "--compile-decode", "--prefix-cache-gib", "1", "--agreement", "--json", str(out)]
    subprocess.run(cmd, check=True, capture_output=True, cwd=root, timeout=300)
    got = json.loads(out.read_text())["results"]["agreement"]
    for name in ("cold", "rollout", "new_keyframe_1_in_8"):
        assert got[name]["same_tokens_as_plain"] == "8/8", (name, got[name])
        assert got[name]["tokens_compared"] == 48
        assert got[name]["max_abs_logprob_diff"] < 1e-4, (name, got[name])
    assert got["cold"]["prefix_tokens_reused"] == 0
    assert got["rollout"]["prefix_tokens_reused"] > got["new_keyframe_1_in_8"]["prefix_tokens_reused"] > 0
