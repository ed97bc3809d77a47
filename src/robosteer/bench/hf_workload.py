"""Workloads and timing helpers shared by the hf benchmarks (``benchmarks/bench_hf_*.py``) and their tests.

The Qwen3-VL-4B architecture with random weights (no download), MemER-sized requests from real MemTable renders
(8 keyframes + 8 recent frames), the rollout variations the benchmarks time (a new frame, a new keyframe), plain
HF ``generate`` as the baseline, the learner's pass of a GRPO step, and a breakdown of where a call's time goes.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch


def qwen3_vl_4b_config(special_ids: dict[str, int]):
    from transformers import Qwen3VLConfig

    text = dict(vocab_size=151936, hidden_size=2560, intermediate_size=9728, num_hidden_layers=36,
                num_attention_heads=32, num_key_value_heads=8, head_dim=128, max_position_embeddings=262144,
                rms_norm_eps=1e-6, tie_word_embeddings=True, bos_token_id=None,
                eos_token_id=special_ids["<|im_end|>"], pad_token_id=special_ids["<|endoftext|>"],
                rope_parameters={"rope_type": "default", "mrope_section": [24, 20, 20], "mrope_interleaved": True,
                                 "rope_theta": 5e6})
    vision = dict(depth=24, hidden_size=1024, intermediate_size=4096, num_heads=16, out_hidden_size=2560,
                  patch_size=16, spatial_merge_size=2, temporal_patch_size=2, num_position_embeddings=2304,
                  deepstack_visual_indexes=[5, 11, 17], hidden_act="gelu_pytorch_tanh")
    return Qwen3VLConfig(text_config=text, vision_config=vision, tie_word_embeddings=True, bos_token_id=None,
                         image_token_id=special_ids["<|image_pad|>"], video_token_id=special_ids["<|video_pad|>"],
                         vision_start_token_id=special_ids["<|vision_start|>"],
                         vision_end_token_id=special_ids["<|vision_end|>"])


def build_planner(arch: str, device: str, image_size: int, new_tokens: int, ckpt: bool = False,
                  dtype_name: str = "auto"):
    from transformers import Qwen3VLForConditionalGeneration

    from robosteer.planners.hf import HFConfig, HFPlanner
    from robosteer.planners.hf.tiny import SPECIALS, build_tokenizer, preprocessor_config, tiny_config

    tok = build_tokenizer()
    ids = {s: tok.convert_tokens_to_ids(s) for s in SPECIALS}
    cfg = qwen3_vl_4b_config(ids) if arch == "qwen3-vl-4b" else tiny_config("qwen3-vl", len(tok), ids)
    dtype = torch.bfloat16 if device.startswith("cuda") else torch.float32
    if dtype_name != "auto":
        dtype = getattr(torch, dtype_name)
    torch.manual_seed(0)
    t0 = time.perf_counter()
    with torch.device(device):
        model = Qwen3VLForConditionalGeneration._from_config(cfg, dtype=dtype, attn_implementation="sdpa")
    model.eval()
    build_s = time.perf_counter() - t0
    hcfg = HFConfig(model=f"(random {arch})", image_size=image_size, max_new_tokens=new_tokens,
                    dtype="bfloat16" if dtype == torch.bfloat16 else "float32", grad_checkpointing=ckpt)
    planner = HFPlanner.from_parts(model, tok, preprocessor_config("qwen3-vl"), hcfg)
    planner.model.to(device)  # the fresh LoRA weights too
    planner.device = torch.device(device)
    return planner, build_s


def memer_requests(n: int, seed: int = 0):
    """``n`` distinct decisions, each 8 keyframes + 8 recent frames of real MemTable renders."""
    from robosteer.planners import make_planner
    from robosteer.planners.base import PlannerRequest
    from robosteer.rollout import rollout

    res = rollout("ButtonUnmaskSwap", [20260601 + seed], make_planner("oracle"), keep_frames=True, record_every=1)[0]
    frames = list(res.video)
    rng = np.random.default_rng(seed)
    out = []
    for j in range(n):
        pick = sorted(rng.choice(len(frames), size=16, replace=False).tolist())
        kf, win = [frames[k] for k in pick[:8]], [frames[k] for k in pick[8:]]
        out.append(PlannerRequest("ButtonUnmaskSwap", f"pick up the red cube, then the blue cube (episode {j})",
                                  window=win, keyframes=kf, seed=20260601, decision=0))
    return out


def fresh_copy(frame, k: int, axis: int = 0):
    """A frame never shown before: ``frame`` with one image row (``axis=0``) or column (``axis=1``) changed,
    as a new object without the planner's cached patches."""
    from dataclasses import replace

    img = frame.image.copy()
    line = img[k % 256, :, :] if axis == 0 else img[:, k % 256, :]
    line ^= 1
    new = replace(frame, image=img)
    for attr in ("_hf_patches", "_small"):
        if hasattr(new, attr):
            delattr(new, attr)
    return new


def with_new_frame(r, k: int):
    """``r`` with its newest window frame replaced by a frame never shown before, its window and keyframes in
    their places (a prefix cache sees the keyframes unchanged)."""
    from dataclasses import replace

    return replace(r, window=r.window[:-1] + [fresh_copy(r.window[-1], k)], decision=r.decision + 1)


def with_new_keyframe(r, k: int):
    """``r`` with its keyframe buffer moved on by one, as when the planner keeps a new keyframe: the oldest
    dropped, a frame never shown before appended (a changed copy of its oldest recent frame, so the tower runs
    for it too: slightly pessimistic, a real new keyframe was seen in the window before). Its prompt prefix
    is new, so a prefix cache misses."""
    from dataclasses import replace

    return replace(r, keyframes=list(r.keyframes[1:]) + [fresh_copy(r.window[0], k, axis=1)])


def sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def once(fn, device: str) -> float:
    """Seconds for one call of ``fn`` (no warm-up: the caller ran one of its shape)."""
    sync(device)
    t0 = time.perf_counter()
    fn()
    sync(device)
    return time.perf_counter() - t0


def timed(fn, device: str, reps: int = 1) -> tuple[float, object]:
    out = fn()  # warm-up (allocations, compilation)
    sync(device)
    t0 = time.perf_counter()
    for _ in range(reps):
        out = fn()
    sync(device)
    return (time.perf_counter() - t0) / reps, out


def plain_generate(planner, reqs, new_tokens: int, logprobs: bool = False, **kw):
    """Plain HF greedy ``generate`` (every image through the tower, HF's own vision attention): the new token
    ids of each request; with ``logprobs`` also each chosen token's log-probability under the raw logits
    (before the min-length processor), normalised as robosteer normalises its own: over the vocabulary less the
    vision placeholder tokens, which robosteer never emits."""
    from robosteer.planners.hf.sampling import _ban
    from robosteer.planners.hf.vision import original_vision_attention

    inputs, p = planner._batch(reqs, pack=False)
    if planner.vision_cache is not None:
        planner.vision_cache.expect(None)  # plain: every image through the tower
    if logprobs:
        kw.update(output_logits=True, return_dict_in_generate=True)
    with torch.no_grad(), original_vision_attention(planner.model.base_model.model.model.visual):
        out = planner.model.generate(**inputs, max_new_tokens=new_tokens, min_new_tokens=new_tokens,
                                     do_sample=False, **kw)
    if not logprobs:
        return out[:, p:].tolist()
    ids = out.sequences[:, p:]
    lp = torch.stack([torch.log_softmax(_ban(x.float(), planner.banned), -1) for x in out.logits], 1)
    return ids.tolist(), lp.gather(-1, ids[..., None])[..., 0].tolist()


def prefix_tokens_reused(planner) -> int:
    """Prompt tokens that kept prefixes have supplied so far (0 before the first generate makes the store)."""
    store = getattr(planner, "_prefixes", None)
    return store.tokens_reused if store is not None else 0


def with_new_keyframes_1_in_8(reqs, off: int):
    """A rollout call in which one decision in 8 has just kept a new keyframe (its prompt prefix is new), the
    others only a new frame: a kept-prefix call that mixes whole prompts and remainders."""
    return [with_new_keyframe(with_new_frame(r, k + off), k + off) if k % 8 == 0 else with_new_frame(r, k + off)
            for k, r in enumerate(reqs)]


def flops_per_decision(cfg, prompt_tokens: float, visual_patches: float) -> float:
    """Forward FLOPs of one prompt: 2 x params x tokens for the language model and the vision tower, plus
    attention scores (causal: half the square)."""
    t = cfg.text_config
    v = cfg.vision_config
    d, L, f = t.hidden_size, t.num_hidden_layers, t.intermediate_size
    kv = t.num_key_value_heads * t.head_dim
    q = t.num_attention_heads * t.head_dim
    lm = L * (d * q * 2 + d * kv * 2 + 3 * d * f)  # q, o, k, v, gate/up/down
    attn = L * 2 * 2 * q * prompt_tokens * prompt_tokens / 2  # QK^T and PV, causal
    vis = v.depth * (4 * v.hidden_size ** 2 + 2 * v.hidden_size * v.intermediate_size)
    vis_attn = v.depth * 2 * 2 * v.hidden_size * 256 * visual_patches  # attention within each frame (256 patches)
    return 2 * lm * prompt_tokens + attn + 2 * vis * visual_patches + vis_attn


def add_hf_settings(ap: argparse.ArgumentParser) -> None:
    """The planner settings both hf benchmarks set on robosteer's paths."""
    ap.add_argument("--padding", default="left", choices=["left", "right"],
                    help="robosteer's paths: HFConfig.padding (right: no padding mask, causal kernel)")
    ap.add_argument("--lora-rollout-dtype", default="float32", choices=["float32", "model", "merged"],
                    help="robosteer's paths: HFConfig.lora_rollout_dtype (model: a bf16 copy of the adapter; "
                         "merged: W + s*B@A copies, no adapter branch)")
    ap.add_argument("--decode-cache-gib", type=float, default=16.0,
                    help="robosteer's paths: HFConfig.decode_cache_gib (earlier calls' decode graphs kept; 0: none)")
    ap.add_argument("--compile-decode", action="store_true",
                    help="robosteer's paths: HFConfig.compile_decode=inductor (the decode step's layers compiled, "
                         "then captured in the CUDA graph)")
    ap.add_argument("--compile-blocks", action="store_true",
                    help="robosteer's paths prefill with HFConfig.compile_blocks=inductor (decode=graph)")
    ap.add_argument("--prefix-cache-gib", type=float, default=0.0,
                    help="robosteer's paths: HFConfig.prefix_cache_gib (prompt prefixes' KV kept across calls; "
                         "needs --padding right; 0: off)")


def apply_hf_settings(planner, a: argparse.Namespace) -> None:
    """Set the flags on ``planner.cfg``, checked as any HFConfig is (a bad value: one RobosteerError line)."""
    from dataclasses import asdict

    from robosteer.planners.hf import HFConfig

    planner.cfg.padding = a.padding
    planner.cfg.lora_rollout_dtype = a.lora_rollout_dtype
    planner.cfg.compile_blocks = "inductor" if a.compile_blocks else "none"
    planner.cfg.decode_cache_gib = a.decode_cache_gib
    planner.cfg.compile_decode = "inductor" if a.compile_decode else "none"
    planner.cfg.prefix_cache_gib = a.prefix_cache_gib
    HFConfig.from_dict(asdict(planner.cfg))


def policy_backward(planner, reqs, comps, adv: torch.Tensor, minibatch: int) -> None:
    """The learner's pass of a GRPO step: log-probabilities with gradient of ``comps`` (the sampled
    completions), the clipped loss against their recorded log-probabilities with advantages ``adv`` [N]
    (Dr.GRPO constant normalisation), LoRA backward, in minibatches. Gradients accumulate."""
    from robosteer.rl.losses import clipped_pg_loss

    norm = float(len(reqs) * planner.cfg.max_new_tokens)
    for lo in range(0, len(reqs), minibatch):
        sl = slice(lo, lo + minibatch)
        logp = planner.logprobs(reqs[sl], comps[sl])
        mask = torch.zeros_like(logp)
        old = torch.zeros_like(logp)
        for i, c in enumerate(comps[sl]):
            mask[i, : len(c.token_ids)] = 1.0
            old[i, : len(c.logprobs)] = torch.tensor(c.logprobs, device=logp.device)
        loss, _ = clipped_pg_loss(logp, old, adv[sl].to(logp.device), mask, 0.2, 0.28, norm)
        loss.backward()
        del logp, loss


def prefix_stats(out: dict, store) -> None:
    out["prefix_store"] = {"hits": store.hits, "misses": store.misses, "tokens_reused": store.tokens_reused,
                           "gib": store.bytes / 2**30}


def answer_all(planner, calls, temperature: float) -> list:
    """The hf planner's completions of every recorded call, as the driver batched them (sampled, seeds 0..)."""
    return [planner.generate(batch, sample=True, temperature=temperature, seeds=list(range(len(batch))))
            for batch in calls]


def breakdown(planner, calls, temperature: float, device: str, cold: bool = True) -> dict:
    """Where one pass over ``calls`` spends its time (seconds per part, summed over the calls). The vision
    tower's share is timed inside the prefill forward and reported on its own row as well (``of which``).
    ``cold=False`` keeps the frames and prompt prefixes already held (as in a rollout's later calls)."""
    parts: dict[str, float] = {}

    def wrap(obj, name, label):
        fn = getattr(obj, name)

        def timed_fn(*args, **kw):
            sync(device)
            t0 = time.perf_counter()
            r = fn(*args, **kw)
            sync(device)
            parts[label] = parts.get(label, 0.0) + time.perf_counter() - t0
            return r

        setattr(obj, name, timed_fn)
        return fn

    loop = planner._decode_loop()
    saved = [(planner, "_batch", wrap(planner, "_batch", "inputs (tokens, patches, host->device)")),
             (planner.model, "forward", wrap(planner.model, "forward", "prefill forward (tower + LM)")),
             (planner, "_positions", wrap(planner, "_positions", "M-RoPE positions (cached per layout)")),
             (loop, "prepare", wrap(loop, "prepare", "KV copy into the static cache")),
             (loop, "decode", wrap(loop, "decode", "decode loop")),
             (loop, "_capture", wrap(loop, "_capture", "decode graph capture"))]
    tower_label = "of which: vision tower (frames not cached)"
    vc = planner.vision_cache
    tower_owner = vc if vc is not None else planner.model.base_model.model.model
    saved.append((tower_owner, "original" if vc is not None else "get_image_features",
                  wrap(tower_owner, "original" if vc is not None else "get_image_features", tower_label)))
    loop.release()  # as after a learner's pass: every shape's graph is captured again, once
    if cold:
        planner.clear_caches(graphs=False)  # no frame and no prompt prefix kept either
    c0 = loop.captures
    try:
        sync(device)
        t0 = time.perf_counter()
        answer_all(planner, calls, temperature)
        sync(device)
        parts["total"] = time.perf_counter() - t0
    finally:
        for obj, name, fn in saved:
            if obj is vc:  # the vision cache keeps the tower's function as a plain attribute
                setattr(obj, name, fn)
            else:
                obj.__dict__.pop(name, None)
    # capture runs inside decode: the decode row is replays and token choice only
    parts["decode loop"] = parts.get("decode loop", 0.0) - parts.get("decode graph capture", 0.0)
    parts["other (python, sampling, outputs)"] = parts["total"] - sum(v for k, v in parts.items()
                                                                      if k not in ("total", tower_label))
    parts["graphs captured"] = loop.captures - c0
    return parts


__all__ = ["add_hf_settings", "answer_all", "apply_hf_settings", "breakdown", "build_planner", "flops_per_decision",
           "fresh_copy", "memer_requests", "once", "plain_generate", "policy_backward", "prefix_stats",
           "prefix_tokens_reused", "qwen3_vl_4b_config", "sync", "timed", "with_new_frame", "with_new_keyframe",
           "with_new_keyframes_1_in_8"]
