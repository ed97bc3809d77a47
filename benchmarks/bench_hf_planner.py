"""GPU throughput of the hf planner on MemER-sized decisions, with plain HF ``generate`` measured in the same run.

Model: the Qwen3-VL-4B architecture (36 layers, width 2560, GQA 32/8, vocab 151,936; 24-layer vision tower of
width 1024, 16 px patches) with random bf16 weights built on the GPU, LoRA rank 16 on q/k/v/o (the planner as
trained). Work: one planner decision = 8 keyframes + 8 recent frames at 256x256 (64 visual tokens each) plus
the MemER text, about 1,200 prompt tokens, and exactly ``--new-tokens`` (40) output tokens (``min_new_tokens``
keeps an untrained model from stopping early, so every path does the same work).

Measured, each path on the same requests:

* ``plain_hf``: ``model.generate`` greedy (the baseline): latency at batch 1, decisions/s at 8 / 32 / 64;
* ``robosteer``: ``HFPlanner.generate`` greedy (per-token log-probabilities recorded), outputs checked
  token for token against ``plain_hf``;
* ``group_first_call``: a GRPO step's first decisions (groups of 8 identical prompts), sampled by the
  planner with the shared prefill, beside plain ``generate`` on the same batch;
* ``prefill``: one forward over the prompts (vision tower + language model), TFLOP/s from an analytic FLOP
  count and % of the card's dense bf16 peak;
* ``grpo_step``: K=8 x B=4 sampled decisions, then log-probabilities with gradient, the clipped policy loss and
  the LoRA backward (minibatches of ``--minibatch``), AdamW step: time split and peak memory.

Usage (device machine): python benchmarks/bench_hf_planner.py --json $OUT/hf_planner.json
CPU smoke test: python benchmarks/bench_hf_planner.py --arch tiny --batches 1,2 --new-tokens 4
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
from robosteer.bench.hf_workload import (add_hf_settings, apply_hf_settings, breakdown, build_planner,  # noqa: E402
                                            flops_per_decision, memer_requests, once, plain_generate,
                                            policy_backward, prefix_stats, prefix_tokens_reused, sync, timed,
                                            with_new_frame, with_new_keyframes_1_in_8)

PEAK_BF16 = {"H100": 989e12, "H200": 989e12}  # dense bf16 tensor-core peak (SXM)


def profiler_table(fn, device: str, path: Path, rows: int = 30) -> str:
    """Run ``fn`` once under torch.profiler (CUDA kernels too on a GPU); its table, sorted by device time, is
    written to ``path`` and returned."""
    from torch.profiler import ProfilerActivity, profile

    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device == "cuda" else [])
    with profile(activities=acts) as prof:
        fn()
        sync(device)
    key = "cuda_time_total" if device == "cuda" else "cpu_time_total"
    table = prof.key_averages().table(sort_by=key, row_limit=rows)
    path.write_text(table)
    return table


def robosteer_generate(planner, reqs):
    return [c.token_ids for c in planner.generate(reqs)]


def agreement(planner, reqs, new_tokens: int, device: str, save=lambda: None, out: dict | None = None) -> dict:
    """robosteer's greedy decode against plain HF greedy on the same inputs, with the planner's settings as
    given (compiled prefill and decode layers, kept prompt prefixes): a cold call (nothing kept), a rollout
    call (one new frame each, keyframes as before: kept prefixes are reused) and a call in which one decision
    in 8 has a new keyframe (its prefix computed, the others reused). Per call: decisions whose tokens equal
    plain HF's (robosteer may stop earlier, at an end token), the largest log-probability difference over the
    tokens both chose alike, the prompt tokens that kept prefixes supplied, and the wall time of both calls
    (compilation included: not a speed figure)."""
    out = {} if out is None else out

    def check(name: str, batch) -> None:
        t0 = time.perf_counter()
        ids, lps = plain_generate(planner, batch, new_tokens, logprobs=True)
        reused0 = prefix_tokens_reused(planner)
        mine = planner.generate(batch)
        sync(device)
        same, worst, tokens = 0, 0.0, 0
        for c, o, lp in zip(mine, ids, lps):
            n = next((i for i, (x, y) in enumerate(zip(c.token_ids, o)) if x != y), len(c.token_ids))
            same += n == len(c.token_ids)
            tokens += n
            worst = max([worst] + [abs(x - y) for x, y in zip(c.logprobs[:n], lp[:n])])
        out[name] = {"same_tokens_as_plain": f"{same}/{len(batch)}", "max_abs_logprob_diff": worst,
                     "tokens_compared": tokens, "prefix_tokens_reused": prefix_tokens_reused(planner) - reused0,
                     "check_wall_s": time.perf_counter() - t0}
        print(f"agreement {name:9s} same tokens {same}/{len(batch)}, max |logprob diff| {worst:.2e} over {tokens} "
              f"tokens, prefix tokens reused {out[name]['prefix_tokens_reused']}", flush=True)
        save()

    planner.clear_caches()
    check("cold", reqs)
    check("rollout", [with_new_frame(r, k + 900) for k, r in enumerate(reqs)])
    check("new_keyframe_1_in_8", with_new_keyframes_1_in_8(reqs, 950))
    return out


def grpo_step(planner, reqs, minibatch: int, device: str) -> dict:
    opt = torch.optim.AdamW(planner.trainable_parameters(), lr=1e-5)
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
    sync(device)
    t0 = time.perf_counter()
    comps = planner.generate(reqs, sample=True, seeds=list(range(len(reqs))))
    sync(device)
    t1 = time.perf_counter()
    rewards = torch.rand(len(reqs) // 8, 8)
    adv = (rewards - rewards.mean(1, keepdim=True)).flatten()
    planner.model.train()
    opt.zero_grad(set_to_none=True)
    policy_backward(planner, reqs, comps, adv, minibatch)
    gn = torch.nn.utils.clip_grad_norm_(planner.trainable_parameters(), 1.0)
    opt.step()
    planner.model.eval()
    sync(device)
    t2 = time.perf_counter()
    peak = torch.cuda.max_memory_allocated() / 2**30 if device.startswith("cuda") else float("nan")
    return {"sequences": len(reqs), "generate_s": t1 - t0, "learn_s": t2 - t1, "step_s": t2 - t0,
            "peak_mem_gib": peak, "grad_norm": float(gn), "minibatch": minibatch}


def compiled_prefill(planner, prefill, flops: float, peak: float | None, device: str) -> dict:
    """The same prefill with each repeated block (decoder layers, vision blocks) compiled in place; restored
    to eager after. Reports time, TFLOP/s and how far the last-position logits move from eager."""
    import torch._dynamo

    ref = prefill().float()
    lists = [m for n, m in planner.model.named_modules() if isinstance(m, torch.nn.ModuleList)
             and n.split(".")[-1] in ("layers", "blocks") and len(m) > 1]
    torch._dynamo.config.cache_size_limit = max(torch._dynamo.config.cache_size_limit, 128)
    saved = [(blk, blk.forward) for ml in lists for blk in ml]
    try:
        t0 = time.perf_counter()
        for blk, fwd in saved:
            blk.forward = torch.compile(fwd, dynamic=False)
        got = prefill().float()  # first call compiles
        sync(device)
        compile_s = time.perf_counter() - t0
        t, _ = timed(prefill, device, 3)
    except Exception as e:  # report, do not hide
        return {"error": f"{type(e).__name__}: {str(e).splitlines()[0][:300]}"}
    finally:
        for blk, fwd in saved:
            blk.forward = fwd
    diff = (got - ref).abs().max().item()
    same_top = float((got.argmax(-1) == ref.argmax(-1)).float().mean())
    return {"s": t, "tflops": flops / t / 1e12, "pct_of_bf16_peak": 100 * flops / t / peak if peak else None,
            "compile_s": compile_s, "blocks_compiled": len(saved), "max_abs_logit_diff": diff,
            "same_argmax_frac": same_top}


def profile_decode(planner, device: str, table_path: Path, reps: int = 20) -> dict:
    """One decode step of the last decode loop state (the largest batch's): milliseconds per graph replay and
    per eager step, the bytes a step must read (decoder weights and ``lm_head`` once, every static KV buffer
    whole: the mask hides unwritten slots but SDPA still reads them) and the bandwidth that implies; the
    eager step's kernels (the graph replays the same ones) as a profiler table."""
    loop = planner._decode_loop()
    st = loop._state
    if st is None:
        return {"error": "no decode state: run a robosteer batch first"}
    kv = st["kv"]
    kv_bytes = sum(t.numel() * t.element_size() for t in kv.keys + kv.values)
    with planner._rollout_adapter():  # the weights the graph was captured over (merged copies, if any)
        w_bytes = sum(p.numel() * p.element_size() for layer in loop.layers for n, p in layer.named_parameters()
                      if "lora_" not in n)  # (LoRA's own weights are a rounding error; merged: not read at all)
        w_bytes += sum(p.numel() * p.element_size() for p in loop.lm_head.parameters())
        out = {"batch": int(st["tok"].shape[0]), "cache_slots": int(kv.keys[0].shape[2]),
               "weight_gb": w_bytes / 1e9, "kv_gb": kv_bytes / 1e9}
        with torch.no_grad(), loop.step_context():
            if st["graph"] is not None:
                st["graph"].replay()
                sync(device)
                t0 = time.perf_counter()
                for _ in range(reps):
                    st["graph"].replay()
                sync(device)
                out["graph_ms"] = (time.perf_counter() - t0) / reps * 1e3
            loop._step(st)
            sync(device)
            t0 = time.perf_counter()
            for _ in range(5):
                loop._step(st)
            sync(device)
            out["eager_ms"] = (time.perf_counter() - t0) / 5 * 1e3
            profiler_table(lambda: loop._step(st), device, table_path)
    ms = out.get("graph_ms", out["eager_ms"])
    out["implied_tb_per_s"] = (w_bytes + kv_bytes) / (ms / 1e3) / 1e12
    out["kernel_table"] = table_path.name
    return out


def decode_mode(planner, reqs, device: str, table: Path | None, parts: bool, cold_table: Path | None = None,
                out: dict | None = None, save=lambda: None) -> dict:
    """One batch of distinct prompts under the planner's current ``compile_decode``: cold (every frame through
    the tower) and rollout (one new frame a decision), each timed after an untimed call of its shape (which
    captures, and compiles where asked); with ``parts`` where each spends its time; with ``table`` one decode
    step's profile; with ``cold_table`` a profiler table of one whole cold call (tower, compiled prefill, KV
    copy; the decode graph's replays appear as graph launches). Results go into ``out`` (returned), and
    ``save()`` is called after each timing, so a run cut off by its time limit keeps the ones done."""

    b = len(reqs)
    planner.clear_caches()  # the last setting's graphs and buffers: memory this one needs

    def cold():  # no frame and no prompt prefix kept (the decode graph is: captured by the untimed call)
        planner.clear_caches(graphs=False)
        return robosteer_generate(planner, reqs)

    t_c, _ = timed(cold, device, 1)
    out = {} if out is None else out
    out.update({"batch": b, "prefix_cache_gib": planner.cfg.prefix_cache_gib, "cold_s": t_c,
                "cold_decisions_per_s": b / t_c})
    save()
    if planner.vision_cache is not None:  # the cache holds every frame of reqs after cold()
        robosteer_generate(planner, [with_new_frame(r, k + 400) for k, r in enumerate(reqs)])
        t_r = once(lambda: robosteer_generate(planner, [with_new_frame(r, k + 500) for k, r in enumerate(reqs)]),
                   device)
        out.update({"rollout_s": t_r, "rollout_decisions_per_s": b / t_r})
        store = getattr(planner, "_prefixes", None)
        if store is not None and planner.cfg.prefix_cache_gib > 0:
            prefix_stats(out, store)
            save()
            # one decision in 8 with a new keyframe: its prefix is computed (prefilled whole), the other 7 reuse
            # theirs; a mixed call (two forwards)
            robosteer_generate(planner, with_new_keyframes_1_in_8(reqs, 700))
            t_m = once(lambda: robosteer_generate(planner, with_new_keyframes_1_in_8(reqs, 800)), device)
            out.update({"rollout_new_keyframe_1_in_8_s": t_m, "rollout_new_keyframe_1_in_8_decisions_per_s": b / t_m})
            prefix_stats(out, store)
            save()
    if parts:
        out["breakdown_cold"] = breakdown(planner, [reqs], 1.0, device)
        if planner.vision_cache is not None:
            out["breakdown_rollout"] = breakdown(planner, [[with_new_frame(r, k + 600) for k, r in enumerate(reqs)]],
                                                 1.0, device, cold=False)
    if cold_table is not None:
        profiler_table(cold, device, cold_table, rows=45)
        out["cold_profile"] = cold_table.name
    if table is not None:
        out["decode_step"] = profile_decode(planner, device, table)
    return out


def prefill_variants(planner, reqs, flops: float, peak: float | None, device: str, compiled: bool) -> dict:
    """The planner's own prefill (``HFPlanner._prefill``, what ``generate`` runs before decoding; vision tower
    included: the frame cache is emptied first) in each padding layout and adapter dtype, and with every block
    compiled when ``compiled``. Settings are restored after."""
    saved = (planner.cfg.padding, planner.cfg.lora_rollout_dtype, planner.cfg.compile_blocks)
    combos = [(lay, dt, "none") for lay in ("left", "right") for dt in ("float32", "model")]
    combos.append(("right", "merged", "none"))
    if compiled:
        combos += [("left", "float32", "inductor"), ("right", "model", "inductor"), ("right", "merged", "inductor")]
    out = {}
    index = list(range(len(reqs)))
    try:
        for lay, dt, comp in combos:
            planner.cfg.padding, planner.cfg.lora_rollout_dtype, planner.cfg.compile_blocks = lay, dt, comp

            def run():
                if planner.vision_cache is not None:
                    planner.vision_cache.clear()
                with torch.no_grad(), planner._rollout_adapter():
                    return planner._prefill(reqs, index, lay)

            name = f"{lay}/{dt}" + ("/compiled" if comp != "none" else "")
            try:
                t0 = time.perf_counter()
                run()  # warm-up (and compilation)
                sync(device)
                first = time.perf_counter() - t0
                t, _ = timed(run, device, 3)
            except Exception as e:  # report, do not hide
                out[name] = {"error": f"{type(e).__name__}: {str(e).splitlines()[0][:300] if str(e) else ''}"}
                print("prefill", name, "failed:", out[name]["error"], flush=True)
                continue
            out[name] = {"s": t, "first_call_s": first, "tflops": flops / t / 1e12,
                         "pct_of_bf16_peak": 100 * flops / t / peak if peak else None}
            print(f"prefill {name:28s} {t * 1e3:8.1f} ms  {flops / t / 1e12:6.1f} TFLOP/s "
                  f"{out[name]['pct_of_bf16_peak'] or float('nan'):5.1f}% of peak", flush=True)
    finally:
        planner.cfg.padding, planner.cfg.lora_rollout_dtype, planner.cfg.compile_blocks = saved
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], allow_abbrev=False)
    ap.add_argument("--arch", default="qwen3-vl-4b", choices=["qwen3-vl-4b", "tiny"])
    ap.add_argument("--batches", default="1,8,32,64")
    ap.add_argument("--new-tokens", type=int, default=40)
    ap.add_argument("--image-size", type=int, default=256)
    ap.add_argument("--minibatch", type=int, default=8)
    ap.add_argument("--prefill-batch", type=int, default=8)
    ap.add_argument("--grad-checkpointing", action="store_true", help="the GRPO step recomputes layer activations")
    ap.add_argument("--skip", default="", help="comma list of paths to skip: grpo_step,robosteer,group,prefill")
    ap.add_argument("--decode", default="graph", choices=["hf", "graph"],
                    help="the robosteer paths' decode loop (graph: robosteer's static-cache loop, CUDA-graph captured)")
    ap.add_argument("--dtype", default="auto", choices=["auto", "bfloat16", "float32"],
                    help="weights (auto: bf16 on CUDA); float32 makes the same-tokens check sharp on random weights")
    ap.add_argument("--profile-prefill", action="store_true", help="torch.profiler table of one prefill (top kernels)")
    ap.add_argument("--profile-decode", action="store_true",
                    help="after the batches, the largest once more (per decode setting): one decode step's time "
                         "(graph replay and eager), the bytes it must read (weights + KV buffers) and the bandwidth "
                         "that implies, a kernel table, and a profiler table of one whole cold call")
    ap.add_argument("--breakdown", action="store_true",
                    help="after the batches, the largest once more (per decode setting): where one cold batch and "
                         "one rollout batch (one new frame a decision) spend their time: inputs, prefill (vision "
                         "tower on its own row), KV copy, graph capture, decode replays")
    ap.add_argument("--then-prefix-cache", type=float, default=0.0, metavar="GIB",
                    help="with --then-compile-decode: then the largest batch once more, compiled decode layers and "
                         "HFConfig.prefix_cache_gib=GIB (rollout decisions prefill only what follows their kept "
                         "prefix; the cold batch starts with none kept)")
    ap.add_argument("--then-compile-decode", action="store_true",
                    help="after the batches: the largest batch (cold and rollout; with --breakdown and "
                         "--profile-decode, theirs) under the compile_decode setting given and then under "
                         "inductor, in this process")
    add_hf_settings(ap)
    ap.add_argument("--compile-prefill", action="store_true",
                    help="also time the prefill with every decoder layer and vision block under torch.compile "
                         "(fused elementwise work), checked against the eager logits")
    ap.add_argument("--grpo-compare", action="store_true",
                    help="the GRPO step with padding left (minibatch 2) and right (minibatch 2 and 8) in one run, "
                         "after one untimed warm-up generate")
    ap.add_argument("--prefill-variants", action="store_true",
                    help="time the planner's own prefill (tower included) in each layout x adapter dtype, and "
                         "compiled with --compile-prefill")
    ap.add_argument("--agreement", action="store_true",
                    help="only check robosteer's greedy decode (the settings given) against plain HF greedy on the "
                         "first of --batches: a cold call, a rollout call, one with 1 in 8 new keyframes; no "
                         "timings (use --dtype float32 on random weights)")
    ap.add_argument("--json", type=Path, default=Path("benchmarks/results/hf_planner.json"))
    a = ap.parse_args()
    if a.then_prefix_cache > 0 and not a.then_compile_decode:
        ap.error("--then-prefix-cache needs --then-compile-decode (it is the step after the compiled decode layers)")
    device = "cuda" if torch.cuda.is_available() else "cpu"
    skip = set(filter(None, a.skip.split(",")))
    planner, build_s = build_planner(a.arch, device, a.image_size, a.new_tokens, a.grad_checkpointing, a.dtype)
    planner.cfg.decode = a.decode
    apply_hf_settings(planner, a)
    cfg = planner.model.base_model.model.config
    batches = [int(b) for b in a.batches.split(",")]
    reqs_all = memer_requests(max(max(batches), 32))
    inputs, p = planner._batch(reqs_all[:1])
    prompt_tokens = int(inputs["attention_mask"].sum())
    vis_tokens = int((inputs["input_ids"] == planner.image_token_id).sum())
    card = torch.cuda.get_device_name() if device == "cuda" else platform.processor() or "cpu"
    out: dict = {"card": card, "arch": a.arch, "robosteer_decode": a.decode,
                 "robosteer_compile_blocks": planner.cfg.compile_blocks,
                 "robosteer_compile_decode": planner.cfg.compile_decode,
                 "robosteer_padding": a.padding, "robosteer_lora_rollout_dtype": a.lora_rollout_dtype,
                 "dtype": str(next(planner.model.parameters()).dtype), "device": device, "build_s": build_s, "prompt_tokens": prompt_tokens,
                 "visual_tokens": vis_tokens, "new_tokens": a.new_tokens,
                 "params": planner.parameter_counts(), "torch": torch.__version__}
    import transformers

    out["transformers"] = transformers.__version__
    print(json.dumps({k: out[k] for k in ("card", "prompt_tokens", "visual_tokens", "params")}), flush=True)
    res: dict = {"plain_hf": {}, "robosteer": {}}
    out["results"] = res
    a.json.parent.mkdir(parents=True, exist_ok=True)

    def failed(name: str, b: int, e: Exception) -> None:
        import traceback

        traceback.print_exc()
        res.setdefault("errors", {})[f"{name}@{b}"] = f"{type(e).__name__}: {str(e).splitlines()[0][:300] if str(e) else ''}"
        save()

    def save() -> None:  # after every measurement: a run cut off by a time limit keeps what it measured
        a.json.write_text(json.dumps(out, indent=2) + "\n")

    if a.agreement:
        planner.cfg.max_new_tokens = a.new_tokens
        res["agreement"] = {"batch": batches[0]}
        agreement(planner, reqs_all[: batches[0]], a.new_tokens, device, save, res["agreement"])
        print(f"wrote {a.json}")
        return
    for b in batches:
        reqs = reqs_all[:b]
        reps = 3 if b == 1 else 1
        t, base_out = timed(lambda: plain_generate(planner, reqs, a.new_tokens), device, reps)
        res["plain_hf"][b] = {"s_per_batch": t, "decisions_per_s": b / t}
        print(f"plain_hf          b={b:3d} {t:7.3f}s/batch {b / t:7.2f} decisions/s", flush=True)
        try:
            if "robosteer" not in skip:
                planner.cfg.max_new_tokens = a.new_tokens

                def cold():  # no frame and no prompt prefix kept: the untimed call of timed() kept both
                    planner.clear_caches(graphs=False)
                    return robosteer_generate(planner, reqs)

                reused0 = prefix_tokens_reused(planner)
                t2, mine = timed(cold, device, reps)
                same = sum(m == o[: len(m)] for m, o in zip(mine, base_out))
                res["robosteer"][b] = {"s_per_batch": t2, "decisions_per_s": b / t2, "same_tokens_as_plain": f"{same}/{b}"}
                store = getattr(planner, "_prefixes", None)
                if store is not None and planner.cfg.prefix_cache_gib > 0:
                    # a cold call reuses no kept prefix (else it would time the warm-up's prefixes and compile inside)
                    res["robosteer"][b]["cold_prefix_tokens_reused"] = prefix_tokens_reused(planner) - reused0
                print(f"robosteer (cold)  b={b:3d} {t2:7.3f}s/batch {b / t2:7.2f} decisions/s same {same}/{b}", flush=True)
                # as in a rollout: each decision brings one new frame, its other 15 were seen by earlier calls
                fresh = [with_new_frame(r, k) for k, r in enumerate(reqs)]
                if planner.vision_cache is not None:
                    planner.vision_cache.clear()
                    with torch.no_grad():
                        for lo in range(0, len(reqs), 8):
                            inp, _ = planner._batch(reqs[lo : lo + 8])
                            planner.model(**inp, logits_to_keep=1, use_cache=False)
                    if planner.cfg.compile_blocks != "none":  # compile this shape first (one new frame each)
                        robosteer_generate(planner, [with_new_frame(r, k + 100) for k, r in enumerate(reqs)])
                    h0, m0 = planner.vision_cache.hits, planner.vision_cache.misses
                    t_w = once(lambda: robosteer_generate(planner, fresh), device)
                    hits, misses = planner.vision_cache.hits - h0, planner.vision_cache.misses - m0
                    res["robosteer"][b].update({"rollout_s_per_batch": t_w, "rollout_decisions_per_s": b / t_w,
                                                "rollout_frames_encoded": f"{misses}/{hits + misses}"})
                    print(f"robosteer (rollout) b={b:3d} {t_w:7.3f}s/batch {b / t_w:7.2f} decisions/s "
                          f"frames encoded {misses}/{hits + misses}", flush=True)
        except Exception as e:  # report it and go on: one failing path must not lose the others
            failed("robosteer", b, e)
        try:
            if "robosteer" not in skip and "group" not in skip and b >= 8:
                # a GRPO step's first calls: b/8 groups of 8 episodes on one seed share their first prompt
                group = [reqs[g] for g in range(b // 8) for _ in range(8)]

                def grouped():
                    if planner.vision_cache is not None:
                        planner.vision_cache.clear()
                    return [c.token_ids for c in planner.generate(group, sample=True, seeds=list(range(len(group))))]

                t4, _ = timed(grouped, device, 1)
                t5, _ = timed(lambda: plain_generate(planner, group, a.new_tokens), device, 1)
                res.setdefault("group_first_call", {})[b] = {
                    "robosteer_sampled_s": t4, "robosteer_decisions_per_s": b / t4,
                    "plain_hf_greedy_s": t5, "plain_hf_decisions_per_s": b / t5}
                print(f"group first call  b={b:3d} robosteer (sampled, shared prefill) {b / t4:7.2f}/s | plain HF "
                      f"{b / t5:7.2f}/s", flush=True)
        except Exception as e:  # report it and go on: one failing path must not lose the others
            failed("group_first_call", b, e)
        save()
    if (a.then_compile_decode or a.breakdown or a.profile_decode) and "robosteer" not in skip:
        # the largest batch once more per decode setting: the one given, then (--then-compile-decode) compiled
        # layers, then (--then-prefix-cache) compiled layers with kept prompt prefixes
        res["decode_modes"] = {}
        reqs = reqs_all[: max(batches)]
        modes = [planner.cfg.compile_decode]
        if a.then_compile_decode:
            modes = list(dict.fromkeys(modes + ["inductor"])) + (["inductor+prefix"] if a.then_prefix_cache > 0 else [])
        for j, mode in enumerate(modes):
            planner.cfg.compile_decode = mode.split("+")[0]
            if mode.endswith("+prefix"):
                planner.cfg.prefix_cache_gib = a.then_prefix_cache
            table = a.json.with_suffix(f".decode_profile_{mode}.txt") if a.profile_decode else None
            cold_table = a.json.with_suffix(".cold_profile.txt") if a.profile_decode and j == 0 else None
            try:
                decode_mode(planner, reqs, device, table, a.breakdown, cold_table,
                            res["decode_modes"].setdefault(mode, {}), save)
            except Exception as e:  # report, do not hide
                failed(f"decode_mode_{mode}", len(reqs), e)
                continue
            r = res["decode_modes"][mode]
            print(f"compile_decode={mode} b={len(reqs)}: cold {r['cold_decisions_per_s']:.2f}/s, rollout "
                  f"{r.get('rollout_decisions_per_s', float('nan')):.2f}/s"
                  + (f", rollout with 1 in 8 new keyframes {r['rollout_new_keyframe_1_in_8_decisions_per_s']:.2f}/s, "
                     f"kept prefixes {json.dumps(r['prefix_store'])}" if "prefix_store" in r else ""), flush=True)
            for k in ("breakdown_cold", "breakdown_rollout", "decode_step"):
                if k in r:
                    print(f"  {k}", json.dumps(r[k]), flush=True)
            save()
    if "prefill" not in skip:
        # prefill
        b = min(a.prefill_batch, len(reqs_all))
        inp, _ = planner._batch(reqs_all[:b], pack=False)

        def prefill():
            if planner.vision_cache is not None:
                planner.vision_cache.expect(None)  # the FLOP count includes the tower: run it
            with torch.no_grad():
                return planner.model(**inp, logits_to_keep=1, use_cache=False).logits

        t, _ = timed(prefill, device, 3)
        if a.profile_prefill:
            print(profiler_table(prefill, device, a.json.with_suffix(".prefill_profile.txt")), flush=True)
        patches = float(inp["pixel_values"].shape[0]) / b
        fl = flops_per_decision(cfg, prompt_tokens, patches) * b
        peak = next((v for k, v in PEAK_BF16.items() if k in card), None)
        res["prefill"] = {"batch": b, "s": t, "tflops": fl / t / 1e12, "flops_per_decision": fl / b,
                          "pct_of_bf16_peak": 100 * fl / t / peak if peak else None,
                          "compute_bound_decisions_per_s": peak / (fl / b) if peak else None}
        print("prefill", json.dumps(res["prefill"]), flush=True)
        if planner.vision_cache is not None:
            # the language model alone (every frame's embedding cached, as in a rollout): FLOPs without the tower
            reqs8 = reqs_all[:b]

            def prefill_lm():
                inp2, _ = planner._batch(reqs8)
                with torch.no_grad():
                    return planner.model(**inp2, logits_to_keep=1, use_cache=False).logits

            t_lm, _ = timed(prefill_lm, device, 3)
            fl_lm = flops_per_decision(cfg, prompt_tokens, 0.0) * b
            res["prefill_language_model"] = {"batch": b, "s": t_lm, "tflops": fl_lm / t_lm / 1e12,
                                             "pct_of_bf16_peak": 100 * fl_lm / t_lm / peak if peak else None}
            print("prefill (tower cached)", json.dumps(res["prefill_language_model"]), flush=True)
        if a.compile_prefill:
            res["prefill_compiled"] = compiled_prefill(planner, prefill, fl, peak, device)
            print("prefill (compiled layers)", json.dumps(res["prefill_compiled"]), flush=True)
        if a.prefill_variants:
            res["prefill_variants"] = prefill_variants(planner, reqs_all[:b], fl, peak, device, a.compile_prefill)
        save()
    if a.grpo_compare:
        saved = planner.cfg.padding
        planner.generate(reqs_all[:32], sample=True, seeds=list(range(32)))  # warm-up: graph capture
        res["grpo_compare"] = {}
        for pad, mb in (("left", 2), ("right", 2), ("right", 8)):
            planner.cfg.padding = pad
            try:
                r = grpo_step(planner, reqs_all[:32], mb, device)
            except Exception as e:  # OOM included: recorded, not hidden
                r = {"error": f"{type(e).__name__}: {str(e).splitlines()[0][:300] if str(e) else ''}"}
            planner.model.zero_grad(set_to_none=True)
            if device.startswith("cuda"):
                torch.cuda.empty_cache()
            res["grpo_compare"][f"{pad}/mb{mb}"] = r
            print("grpo_step", pad, mb, json.dumps(r), flush=True)
            save()
        planner.cfg.padding = saved
    if "grpo_step" not in skip:
        try:
            res["grpo_step"] = grpo_step(planner, reqs_all[:32], a.minibatch, device)
            res["grpo_step"]["grad_checkpointing"] = a.grad_checkpointing
        except Exception as e:  # OOM included: recorded, not hidden
            import traceback

            traceback.print_exc()
            res["grpo_step"] = {"error": f"{type(e).__name__}: {str(e)[:300]}"}
        print("grpo_step", json.dumps(res["grpo_step"]), flush=True)
    loop = getattr(planner, "_loop", None)
    if loop is not None:
        out["decode_loop"] = {"cuda_graph": loop.use_graph and device == "cuda", "graph_error": loop.graph_error}
    save()
    print(f"wrote {a.json}")


if __name__ == "__main__":
    from robosteer.errors import RobosteerError

    try:
        main()
    except RobosteerError as e:  # a bad setting: one line
        sys.exit(f"bench_hf_planner: {e}")
