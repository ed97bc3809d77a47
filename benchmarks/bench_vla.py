"""Control steps per second with the embedded token-action VLA in the loop, batched against one at a time.

* ``batched``: 64 MemTable-Goal episodes stepped together to their ends (``robosteer.vla.rollout.run_policy``):
  each control step renders the running episodes' frames, encodes them with their prompts, decodes the three
  action tokens of every episode in one KV-cached pass and steps the world once; the time is split into env
  (world step), render, encode and policy (act).
* ``sequential``: the same episodes (same tasks, states and seeds) one at a time through the same code.

Both runs use the same per-episode seeds, so each episode takes the same actions in both (checked: equal step
counts). The ratio inside one run is the figure to trust; absolute rates depend on the machine.

* ``policy_split``: one batched ``act`` over the episodes' frames against the image encoder alone, with the
  encoder's multiply-adds per frame: what bounds the batched rate.
* ``grpo_step``: one step of ``robosteer vla train`` for each module (soft prompt, prefix) on one task: the
  rollouts (``robosteer.vla.trainer.collect``, split into env / render / encode / policy) and the update
  (``grpo_update``: encode, teacher-forced log-probs, backward through the module, optimizer step). Dynamic
  sampling is off so the update runs even when every reward is equal (a random-weight policy never succeeds).

* ``--act-loops graph,cache``: each act loop (``robosteer.vla.policy``: the shared static-buffer decode loop,
  CUDA graphs on a GPU, against transformers' growing cache) measured the same way over the same episodes in
  one run, with the ratio of each to the first and whether their episodes took the same number of steps.

Usage: python benchmarks/bench_vla.py [--policy DIR] [--episodes 64] [--threads 2] [--device cuda]
                                      [--act-loops graph,cache] [--json benchmarks/results/vla.json]
"""

from __future__ import annotations

import argparse
import json
import platform
from pathlib import Path



def _policy(path: str | None, device: str, act_loop: str, base=None):
    """The policy folder (default: the tiny VLA, random weights) on ``device``; ``base``: a policy whose model,
    tokenizer and statistics are reused (one model timed with each act loop)."""
    from robosteer.envs.memtable.goal import GOAL_TASKS
    from robosteer.vla.action_tokenizer import ActionStats
    from robosteer.vla.policy import VLAPolicy, build_tiny_vla

    if base is not None:
        return VLAPolicy(base.model, base.tokenizer, base.stats, device, base.processor, act_loop)
    if path:
        return VLAPolicy.load(path, device=device, act_loop=act_loop)
    model, tok = build_tiny_vla([t.instruction for t in GOAL_TASKS])
    return VLAPolicy(model, tok, ActionStats([-1.0, -1.0, 0.0], [1.0, 1.0, 1.0], [True, True, False]), device,
                     act_loop=act_loop)


def run(policy, tasks: list[int], states: list[int], seeds: list[int]) -> dict:
    """The episodes stepped together to their ends (``run_policy``), with the time split into its parts."""
    from robosteer.envs.memtable.goal import GoalEnv
    from robosteer.vla.rollout import run_policy

    parts: dict[str, float] = {}
    ep = run_policy(GoalEnv(tasks, states, noise_seeds=seeds), policy, seeds, timings=parts)
    total = sum(parts.values())
    steps = int(ep.steps.sum())
    return {"control_steps": steps, "seconds": total, "steps_per_s": steps / total,
            "split_s": {k: round(v, 4) for k, v in parts.items()}, "episode_steps": ep.steps.tolist()}


def policy_split(policy, n: int, repeats: int = 20) -> dict:
    """Where one batched ``act`` over ``n`` frames goes: the image encoder alone (``vision_backbone``), the
    whole act (encoder, prefill, two KV-cached decode passes, sampling), and the encoder's multiply-adds per
    frame (convolutions, counted from their shapes)."""
    import statistics
    import time

    import torch

    from robosteer.envs.memtable.goal import GOAL_TASKS, GoalEnv

    env = GoalEnv([i % 10 for i in range(n)], [1000 + i for i in range(n)])
    batch = policy.encode(env.observe(), [GOAL_TASKS[i % 10].instruction for i in range(n)])
    seeds = list(range(n))
    vision = policy.model.vision_backbone
    macs = 0

    def count(mod, inp, out):
        nonlocal macs
        macs += out[0].numel() * mod.in_channels // mod.groups * mod.kernel_size[0] * mod.kernel_size[1]

    hooks = [m.register_forward_hook(count) for m in vision.modules() if isinstance(m, torch.nn.Conv2d)]
    with torch.no_grad():
        vision(batch.pixel_values[:1])
    for h in hooks:
        h.remove()

    sync = torch.cuda.synchronize if policy.device.type == "cuda" else (lambda: None)

    def timed(fn) -> float:
        fn()
        out = []
        for _ in range(repeats):
            sync()
            t0 = time.perf_counter()
            fn()
            sync()
            out.append(time.perf_counter() - t0)
        return statistics.median(out)

    with torch.no_grad():
        t_vision = timed(lambda: vision(batch.pixel_values))
    t_act = timed(lambda: policy.act(batch, True, 1.0, seeds))
    return {"frames": n, "act_ms": round(1e3 * t_act, 2), "vision_ms": round(1e3 * t_vision, 2),
            "vision_share": round(t_vision / t_act, 3), "vision_mmacs_per_frame": round(macs / 1e6, 2),
            "vision_gflops": round(2 * macs * n / t_vision / 1e9, 1),
            "bound_steps_per_s": round(n / t_act, 0)}


def measure(policy, args) -> dict:
    """Every figure of the benchmark for one policy (one act loop)."""
    import torch

    n = args.episodes
    tasks = [i % 10 for i in range(n)]
    states = [1000 + i for i in range(n)]
    seeds = [7_000 + i for i in range(n)]
    run(policy, tasks, states, seeds)  # warm-up: first-call costs (and a GPU's graph captures) out of both
    batched = run(policy, tasks, states, seeds)
    k = min(args.sequential_episodes, n)
    seq = [run(policy, [tasks[i]], [states[i]], [seeds[i]]) for i in range(k)]
    seq_steps = sum(r["control_steps"] for r in seq)
    seq_s = sum(r["seconds"] for r in seq)
    sequential = {"episodes": k, "control_steps": seq_steps, "seconds": seq_s, "steps_per_s": seq_steps / seq_s,
                  "split_s": {p: round(sum(r["split_s"][p] for r in seq), 4) for p in seq[0]["split_s"]}}
    same = [r["episode_steps"][0] for r in seq] == batched["episode_steps"][:k]
    from robosteer.bench.vla import grpo_step

    sync = torch.cuda.synchronize if policy.device.type == "cuda" else None
    grpo_step(policy, "soft_prompt", args.grpo_task, args.grpo_rollouts, sync)  # warm-up: first backward's costs
    grpo = [grpo_step(policy, kind, args.grpo_task, args.grpo_rollouts, sync) for kind in ("soft_prompt", "prefix")]
    return {"act_loop": policy.act_loop, "batched": batched, "sequential": sequential,
            "speedup": batched["steps_per_s"] / sequential["steps_per_s"], "same_episodes": same, "grpo_step": grpo,
            "policy_split": policy_split(policy, n)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", default=None, help="A policy folder (default: the tiny VLA, random weights).")
    ap.add_argument("--episodes", type=int, default=64)
    ap.add_argument("--sequential-episodes", type=int, default=8,
                    help="How many of the episodes the one-at-a-time run repeats (it is slow).")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--act-loops", default="auto", help="Comma-separated act loops (auto, graph, cache) timed "
                    "over the same episodes in this run; the first gives the headline figures.")
    ap.add_argument("--grpo-task", default="blue_on_pad", help="The task of the timed GRPO steps.")
    ap.add_argument("--grpo-rollouts", type=int, default=8)
    ap.add_argument("--json", default="benchmarks/results/vla.json")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    loops = [x.strip() for x in args.act_loops.split(",") if x.strip()]
    first = _policy(args.policy, args.device, loops[0])
    results = [measure(first, args)] + [measure(_policy(args.policy, args.device, lp, first), args) for lp in loops[1:]]
    head = results[0]
    batched, sequential, split, grpo = head["batched"], head["sequential"], head["policy_split"], head["grpo_step"]
    n = args.episodes
    out = {"benchmark": "vla control steps", "episodes": n, "threads": args.threads, "device": str(first.device),
           "act_loop": head["act_loop"], "policy": args.policy or "tiny VLA (random weights)",
           "parameters": int(sum(p.numel() for p in first.model.parameters())),
           "batched": {k_: v for k_, v in batched.items() if k_ != "episode_steps"}, "sequential": sequential,
           "speedup": head["speedup"], "same_episodes": head["same_episodes"], "grpo_step": grpo,
           "policy_split": split,
           "machine": {"cpu": platform.processor() or platform.machine(), "python": platform.python_version(),
                       "torch": torch.__version__, "transformers": __import__("transformers").__version__,
                       "gpu": torch.cuda.get_device_name() if first.device.type == "cuda" else None}}
    if len(results) > 1:
        out["act_loops"] = [{"act_loop": r["act_loop"], "steps_per_s": r["batched"]["steps_per_s"],
                             "split_s": r["batched"]["split_s"], "sequential_steps_per_s": r["sequential"]["steps_per_s"],
                             "act_ms": r["policy_split"]["act_ms"],
                             "grpo_step_s": {g["module"]: g["seconds"] for g in r["grpo_step"]},
                             "grpo_rollout_s": {g["module"]: g["rollout_s"] for g in r["grpo_step"]},
                             "batched_vs_first": r["batched"]["steps_per_s"] / batched["steps_per_s"],
                             "same_episode_steps_as_first": r["batched"]["episode_steps"] == batched["episode_steps"]}
                            for r in results]
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    for r in results:
        b, sp = r["batched"], r["policy_split"]
        print(f"act loop {r['act_loop']}: batched x{n}: {b['steps_per_s']:.0f} control steps/s {b['split_s']}; one at "
              f"a time: {r['sequential']['steps_per_s']:.0f}/s; speedup {r['speedup']:.1f}x; same episodes: "
              f"{r['same_episodes']}")
        print(f"  one act over {n} frames: {sp['act_ms']} ms, of which the image encoder {sp['vision_ms']} ms "
              f"({sp['vision_mmacs_per_frame']} M multiply-adds a frame, {sp['vision_gflops']} GFLOP/s); the policy "
              f"alone bounds the loop at {sp['bound_steps_per_s']:.0f} steps/s")
        for g in r["grpo_step"]:
            print(f"  one GRPO step, {g['module']}: {g['seconds']:.2f}s {g['split_s']}")
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
