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

Usage: python benchmarks/bench_vla.py [--policy DIR] [--episodes 64] [--threads 2]
                                      [--json benchmarks/results/vla.json]
"""

from __future__ import annotations

import argparse
import json
import platform
from pathlib import Path



def _policy(path: str | None):
    from robosteer.envs.memtable.goal import GOAL_TASKS
    from robosteer.vla.action_tokenizer import ActionStats
    from robosteer.vla.policy import VLAPolicy, build_tiny_vla

    if path:
        return VLAPolicy.load(path)
    model, tok = build_tiny_vla([t.instruction for t in GOAL_TASKS])
    return VLAPolicy(model, tok, ActionStats([-1.0, -1.0, 0.0], [1.0, 1.0, 1.0], [True, True, False]))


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

    def timed(fn) -> float:
        fn()
        out = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            out.append(time.perf_counter() - t0)
        return statistics.median(out)

    with torch.no_grad():
        t_vision = timed(lambda: vision(batch.pixel_values))
    t_act = timed(lambda: policy.act(batch, True, 1.0, seeds))
    return {"frames": n, "act_ms": round(1e3 * t_act, 2), "vision_ms": round(1e3 * t_vision, 2),
            "vision_share": round(t_vision / t_act, 3), "vision_mmacs_per_frame": round(macs / 1e6, 2),
            "vision_gflops": round(2 * macs * n / t_vision / 1e9, 1),
            "bound_steps_per_s": round(n / t_act, 0)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", default=None, help="A policy folder (default: the tiny VLA, random weights).")
    ap.add_argument("--episodes", type=int, default=64)
    ap.add_argument("--sequential-episodes", type=int, default=8,
                    help="How many of the episodes the one-at-a-time run repeats (it is slow).")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--grpo-task", default="blue_on_pad", help="The task of the timed GRPO steps.")
    ap.add_argument("--grpo-rollouts", type=int, default=8)
    ap.add_argument("--json", default="benchmarks/results/vla.json")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    policy = _policy(args.policy)
    n = args.episodes
    tasks = [i % 10 for i in range(n)]
    states = [1000 + i for i in range(n)]
    seeds = [7_000 + i for i in range(n)]
    run(policy, [6], [1000], [1])  # warm-up: first-call costs out of both
    batched = run(policy, tasks, states, seeds)
    k = min(args.sequential_episodes, n)
    seq = [run(policy, [tasks[i]], [states[i]], [seeds[i]]) for i in range(k)]
    seq_steps = sum(r["control_steps"] for r in seq)
    seq_s = sum(r["seconds"] for r in seq)
    sequential = {"episodes": k, "control_steps": seq_steps, "seconds": seq_s, "steps_per_s": seq_steps / seq_s,
                  "split_s": {p: round(sum(r["split_s"][p] for r in seq), 4) for p in seq[0]["split_s"]}}
    same = [r["episode_steps"][0] for r in seq] == batched["episode_steps"][:k]
    from robosteer.bench.vla import grpo_step

    grpo = [grpo_step(policy, kind, args.grpo_task, args.grpo_rollouts) for kind in ("soft_prompt", "prefix")]
    split = policy_split(policy, n)
    out = {"benchmark": "vla control steps", "episodes": n, "threads": args.threads,
           "policy": args.policy or "tiny VLA (random weights)",
           "parameters": int(sum(p.numel() for p in policy.model.parameters())),
           "batched": {k_: v for k_, v in batched.items() if k_ != "episode_steps"}, "sequential": sequential,
           "speedup": batched["steps_per_s"] / sequential["steps_per_s"], "same_episodes": same, "grpo_step": grpo,
           "policy_split": split,
           "machine": {"cpu": platform.processor() or platform.machine(), "python": platform.python_version(),
                       "torch": torch.__version__, "transformers": __import__("transformers").__version__}}
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    print(f"batched x{n}: {batched['steps_per_s']:.0f} control steps/s {batched['split_s']}; one at a time: "
          f"{sequential['steps_per_s']:.0f}/s; speedup {out['speedup']:.1f}x; same episodes: {same}")
    print(f"one act over {n} frames: {split['act_ms']} ms, of which the image encoder {split['vision_ms']} ms "
          f"({split['vision_mmacs_per_frame']} M multiply-adds a frame, {split['vision_gflops']} GFLOP/s); the policy "
          f"alone bounds the loop at {split['bound_steps_per_s']:.0f} steps/s")
    for g in grpo:
        print(f"one GRPO step, {g['module']}: {g['seconds']:.2f}s {g['split_s']}")
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
