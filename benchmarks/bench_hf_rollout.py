"""A real GRPO step's planner calls, answered by the hf planner, with plain HF ``generate`` on the same calls.

The decisions/s of ``bench_hf_planner.py`` come from made-up batches (every prompt distinct, or groups of
one prompt repeated). This benchmark takes the calls from a real rollout instead:

1. a **driver** planner (the tiny SFT planner on the CPU, sampling at ``--temperature``) plays one GRPO step
   on MemTable: ``--groups`` groups of ``--k`` episodes, each group on one train seed, through the lock-step
   driver, and every planner call (the batch of all pending requests of that round) is recorded with its
   frames: real keyframe buffers, FIFO windows and episode divergence inside a group;
2. the **hf planner** (the Qwen3-VL-4B architecture, random bf16 weights, LoRA rank 16; ``--arch tiny`` on the
   CPU) answers each recorded call with ``HFPlanner.generate`` (sampled, shared prefill of identical prompts,
   frames keyed by content, vision cache, decode loop), and plain HF ``generate`` answers the same calls
   (greedy, every prompt through the tower) as the baseline. Both decode exactly ``--new-tokens`` tokens a
   decision (``min_new_tokens`` for plain HF; an untrained model seldom emits its end token).

Reported: decisions/s over the whole step for each path, per-call batch size, distinct prompts and frames
the tower encoded, prompt tokens per decision; with ``--learn left/2,right/8``, the learner's half of the step
on the same decisions (log-probabilities with gradient, clipped loss with the driver's rewards as group-centred
advantages, LoRA backward, AdamW) per padding layout and minibatch, with peak memory. The driver's outputs decide what the env does; the hf
planner's outputs are discarded (random weights).

Usage (device machine): python benchmarks/bench_hf_rollout.py --driver ckpt:runs/sft/checkpoints/001000 \\
    --json $OUT/hf_rollout.json [--padding right --lora-rollout-dtype model]
CPU smoke test: python benchmarks/bench_hf_rollout.py --arch tiny --groups 2 --new-tokens 4
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
from robosteer.bench.hf_workload import (add_hf_settings, answer_all, apply_hf_settings, breakdown,  # noqa: E402
                                            build_planner, plain_generate, policy_backward, prefix_stats, sync)


def record_step(driver_spec: str, task: str, groups: int, k: int, temperature: float, seed: int):
    """The planner calls of one GRPO step's rollouts: a list of calls, each the list of that round's requests."""
    from robosteer.envs.registry import SPLITS
    from robosteer.planners.base import load_planner
    from robosteer.rollout import RolloutConfig, RolloutStats, rollout

    driver = load_planner(driver_spec)
    rng = np.random.default_rng(seed)
    lo, hi = SPLITS["train"]
    seeds = [int(x) for x in rng.integers(lo, hi, size=groups)]  # as the trainer draws them
    eps = [s for s in seeds for _ in range(k)]
    sample_seeds = [int(x) for x in rng.integers(2**62, size=len(eps))]
    rec: list = []
    calls: list = []  # each generate call's requests, as the driver batched them
    inner = driver.generate

    def generate(requests, *args, **kw):
        calls.append(list(requests))
        return inner(requests, *args, **kw)

    driver.generate = generate
    stats = RolloutStats()
    t0 = time.perf_counter()
    res = rollout(task, eps, driver, RolloutConfig(sample=True, temperature=temperature), stats=stats, record=rec,
                  sample_seeds=sample_seeds)
    wall = time.perf_counter() - t0
    owner = {id(q): i for i, r in enumerate(rec) for q, _ in r}  # request -> the episode that asked
    episodes = [[owner[id(q)] for q in batch] for batch in calls]  # who asked, per call
    if len(calls) != stats.planner_calls or sum(map(len, calls)) != stats.planner_requests:
        raise RuntimeError("the recorded calls do not match the driver's planner calls")
    info = {"driver": driver_spec, "task": task, "groups": groups, "k": k, "temperature": temperature,
            "train_seeds": seeds, "episodes": len(eps), "success": float(np.mean([r.success for r in res])),
            "rollout_s": wall, "calls": len(calls), "decisions": sum(map(len, calls)),
            "progress": [float(r.progress) for r in res]}
    return calls, episodes, info


def learn_step(planner, calls, episodes, comps, progress, k: int, minibatch: int, device: str) -> dict:
    """The learner's half of the GRPO step on the replayed decisions: log-probabilities with gradient of the
    hf planner's own sampled completions, the clipped loss with group-centred advantages from the driver's
    episode rewards, LoRA backward in minibatches, one AdamW step (lr 0: the weights stay as they were, so
    variants compare on the same model). Time and peak memory."""

    reqs = [r for batch in calls for r in batch]
    outs = [c for batch in comps for c in batch]
    eps = [e for batch in episodes for e in batch]
    reward = torch.tensor(progress)
    group_mean = reward.view(-1, k).mean(1).repeat_interleave(k)
    adv = (reward - group_mean)[torch.tensor(eps)]
    opt = torch.optim.AdamW(planner.trainable_parameters(), lr=0.0)
    if device.startswith("cuda"):
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats()
    sync(device)
    t0 = time.perf_counter()
    planner.model.train()
    opt.zero_grad(set_to_none=True)
    policy_backward(planner, reqs, outs, adv, minibatch)
    opt.step()
    planner.model.eval()
    sync(device)
    peak = torch.cuda.max_memory_allocated() / 2**30 if device.startswith("cuda") else float("nan")
    return {"decisions": len(reqs), "minibatch": minibatch, "learn_s": time.perf_counter() - t0,
            "peak_mem_gib": peak}


def main() -> None:

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], allow_abbrev=False)
    ap.add_argument("--driver", default="ckpt:runs/sft/checkpoints/001000",
                    help="the planner that plays the episodes (a tiny SFT checkpoint)")
    ap.add_argument("--task", default="ButtonUnmaskSwap")
    ap.add_argument("--groups", type=int, default=8)
    ap.add_argument("--k", type=int, default=8)
    ap.add_argument("--temperature", type=float, default=0.7)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--arch", default="qwen3-vl-4b", choices=["qwen3-vl-4b", "tiny"])
    ap.add_argument("--new-tokens", type=int, default=40)
    ap.add_argument("--image-size", type=int, default=256)
    add_hf_settings(ap)
    ap.add_argument("--skip-plain", action="store_true", help="no plain-HF baseline (only to save time)")
    ap.add_argument("--breakdown", action="store_true",
                    help="a second, instrumented pass: time in input building, prefill, M-RoPE positions, "
                         "KV copy and decode (synchronised around each, so it runs a little slower)")
    ap.add_argument("--learn", default="",
                    help="comma list of padding/minibatch variants of the learner's step on the replayed "
                         "decisions, e.g. left/2,right/2,right/8 (errors such as OOM are recorded)")
    ap.add_argument("--passes", type=int, default=1,
                    help="answer the recorded calls this many times (robosteer only after the first): later passes "
                         "show a step whose compiled kernels exist, as every GRPO step after the first")
    ap.add_argument("--then-compile-decode", action="store_true",
                    help="after the passes (and breakdown): as many passes again (at least 2; the first compiles) "
                         "with compile_decode=inductor, in this process")
    ap.add_argument("--json", type=Path, default=Path("benchmarks/results/hf_rollout.json"))
    a = ap.parse_args()
    learn = []
    for v in filter(None, a.learn.split(",")):
        pad, _, mb = v.partition("/")
        if pad not in ("left", "right") or not mb.isdigit() or int(mb) < 1:
            ap.error(f"--learn {v!r}: use PADDING/MINIBATCH, padding left or right, e.g. right/8")
        learn.append((v, pad, int(mb)))
    device = "cuda" if torch.cuda.is_available() else "cpu"

    calls, episodes, info = record_step(a.driver, a.task, a.groups, a.k, a.temperature, a.seed)
    print(json.dumps({k: v for k, v in info.items() if k != "progress"}), flush=True)
    planner, _ = build_planner(a.arch, device, a.image_size, a.new_tokens)
    planner.cfg.decode = "graph"
    planner.cfg.max_new_tokens = a.new_tokens
    apply_hf_settings(planner, a)
    card = torch.cuda.get_device_name() if device == "cuda" else "cpu"
    import transformers

    out = {"card": card, "arch": a.arch, "torch": torch.__version__, "transformers": transformers.__version__,
           "settings": {"padding": a.padding, "lora_rollout_dtype": a.lora_rollout_dtype,
                        "prefix_cache_gib": planner.cfg.prefix_cache_gib,
                        "compile_blocks": planner.cfg.compile_blocks, "new_tokens": a.new_tokens,
                        "decode_cache_gib": planner.cfg.decode_cache_gib, "compile_decode": planner.cfg.compile_decode},
           "rollout": info, "calls": []}
    a.json.parent.mkdir(parents=True, exist_ok=True)

    # warm-up on a copy of the first call's shape (CUDA graph capture, allocator; compilation if on): not timed
    planner.generate(calls[0][:8], sample=True, temperature=a.temperature, seeds=list(range(8)))
    # the timed pass starts as a GRPO step does after the learner's pass: no decode graph, no frame and no
    # prompt prefix kept (the weights changed since the last step)
    planner.clear_caches()
    loop = planner._decode_loop()
    c0, a0 = loop.captures, loop.allocations
    total = {"robosteer_s": 0.0, "plain_s": 0.0}
    comps: list = []
    for j, batch in enumerate(calls):
        index = planner._distinct(batch, share=True)
        lengths = [len(planner._encode(r)[0]) for r in batch]
        m0 = planner.vision_cache.misses if planner.vision_cache is not None else 0
        sync(device)
        t0 = time.perf_counter()
        comps.append(planner.generate(batch, sample=True, temperature=a.temperature, seeds=list(range(len(batch)))))
        sync(device)
        t_r = time.perf_counter() - t0
        row = {"requests": len(batch), "distinct_prompts": len(set(index)),
               "frames": sum(len(r.keyframes[-8:]) + len(r.window[-8:]) for r in batch),
               "frames_encoded": (planner.vision_cache.misses - m0) if planner.vision_cache is not None else None,
               "prompt_tokens_mean": float(np.mean(lengths)), "robosteer_s": t_r}
        if not a.skip_plain:
            sync(device)
            t0 = time.perf_counter()
            plain_generate(planner, batch, a.new_tokens)
            sync(device)
            row["plain_s"] = time.perf_counter() - t0
            total["plain_s"] += row["plain_s"]
        total["robosteer_s"] += t_r
        out["calls"].append(row)
        print(f"call {j:2d}: {row['requests']:3d} requests, {row['distinct_prompts']:3d} distinct, frames encoded "
              f"{row['frames_encoded']}/{row['frames']}, {row['prompt_tokens_mean']:.0f} prompt tokens: robosteer "
              f"{t_r:6.2f} s" + (f", plain HF {row['plain_s']:6.2f} s" if "plain_s" in row else ""), flush=True)
        a.json.write_text(json.dumps(out, indent=2) + "\n")
    n = info["decisions"]
    out["decisions_per_s"] = {"robosteer": n / total["robosteer_s"]}
    if not a.skip_plain:
        out["decisions_per_s"]["plain_hf"] = n / total["plain_s"]
        out["speedup"] = total["plain_s"] / total["robosteer_s"]
    out["totals"] = total
    out["decode_graphs"] = {"captured": loop.captures - c0, "buffers_built": loop.allocations - a0,
                            "decode_cache_gib": planner.cfg.decode_cache_gib}
    store = getattr(planner, "_prefixes", None)
    if store is not None and planner.cfg.prefix_cache_gib > 0:  # the first pass's kept-prefix use
        prefix_stats(out, store)
        out["prefix_store"]["prompt_tokens"] = int(sum(r["prompt_tokens_mean"] * r["distinct_prompts"]
                                                       for r in out["calls"]))
        print("kept prefixes", json.dumps(out["prefix_store"]), flush=True)
    def later_passes(count: int, key: str) -> None:
        for k in range(count):  # the same calls again, as the next GRPO step would make them: compiled kernels
            # kept, decode graphs freed by the learner, the new step's frames not yet encoded
            planner.clear_caches()  # the next step's weights are new: nothing kept is valid
            c1 = loop.captures
            sync(device)
            t0 = time.perf_counter()
            answer_all(planner, calls, a.temperature)
            sync(device)
            t_p = time.perf_counter() - t0
            out.setdefault(key, []).append({"robosteer_s": t_p, "decisions_per_s": n / t_p,
                                            "graphs_captured": loop.captures - c1})
            print(f"{key} {k + 1}: robosteer {t_p:6.2f} s, {n / t_p:6.2f} decisions/s, "
                  f"{loop.captures - c1} graphs captured", flush=True)
            a.json.write_text(json.dumps(out, indent=2) + "\n")

    later_passes(a.passes - 1, "later_passes")
    if a.breakdown:
        out["breakdown_s"] = breakdown(planner, calls, a.temperature, device)
        print("breakdown", json.dumps(out["breakdown_s"]), flush=True)
        a.json.write_text(json.dumps(out, indent=2) + "\n")
    if a.then_compile_decode and planner.cfg.compile_decode != "inductor":
        planner.cfg.compile_decode = "inductor"  # the same process: same machine, model and compiled prefill
        later_passes(max(a.passes, 2), "compile_decode_passes")  # the first of them compiles the decode steps
        if a.breakdown:
            out["compile_decode_breakdown_s"] = breakdown(planner, calls, a.temperature, device)
            print("breakdown (compile_decode)", json.dumps(out["compile_decode_breakdown_s"]), flush=True)
        a.json.write_text(json.dumps(out, indent=2) + "\n")
    saved = planner.cfg.padding
    for variant, pad, mb in learn:
        planner.cfg.padding = pad
        try:
            r = learn_step(planner, calls, episodes, comps, info["progress"], a.k, mb, device)
        except Exception as e:  # OOM included: recorded, not hidden
            r = {"error": f"{type(e).__name__}: {str(e).splitlines()[0][:300] if str(e) else ''}"}
        planner.model.zero_grad(set_to_none=True)
        out.setdefault("learn", {})[variant] = r
        print("learn", variant, json.dumps(r), flush=True)
        a.json.write_text(json.dumps(out, indent=2) + "\n")
    planner.cfg.padding = saved
    a.json.write_text(json.dumps(out, indent=2) + "\n")
    print(json.dumps({"decisions": n, **out["decisions_per_s"], **total}), flush=True)
    print(f"wrote {a.json}")


if __name__ == "__main__":
    from robosteer.errors import RobosteerError

    try:
        main()
    except RobosteerError as e:  # a missing driver checkpoint, a bad setting: one line
        sys.exit(f"bench_hf_rollout: {e}")
