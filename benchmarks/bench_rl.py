"""GRPO step time on the CPU and what the lock-step batched driver buys, measured side by side in one run.

* ``grpo_step``: full GRPO optimizer steps (rollouts of B groups of K episodes, DAPO filtering, the clipped
  loss, AdamW) at K=8, B=8 by default on ButtonUnmaskSwap, with the time split into env / generate / learn;
* ``shared_memory``: the same GRPO steps (same seeds, so the same rewards) with the tiny planner building
  the frame memory once per distinct request and letting every row that reads it attend to that one copy
  (the default: a group's K first calls are identical) and once per request (``TinyPlanner.share_memory =
  False``);
* ``frame_cache``: the same GRPO steps with the tiny planner keeping frame encodings on the frames and, the
  frame memory frozen (``--freeze memory``, the study preset's setting), frame memories on the requests
  (``TinyPlanner.cache_frames``, the default) against rebuilding them on every call (``False``, as before),
  for ``freeze`` none and memory;
* ``downsample``: the frame pooling (256 -> 64 px) against the plain one-``sum`` version it replaced;
* ``batched`` vs ``per_episode``: the same sampled rollouts (same seeds, same per-episode sample seeds, so the
  same outputs) run by the lock-step driver (one ``generate`` answers every pending request) and with one
  planner call per episode (each episode rolled out alone). Ratios inside one run are the figure to trust.

The planner is a checkpoint (``--planner ckpt:runs/sft/last``), or a fresh default-size tiny planner with
constrained decoding when none is given (same compute per token; its outputs are always well-formed).

Usage: python benchmarks/bench_rl.py [--planner ckpt:PATH] [--groups 8] [--group-size 8] [--steps 2]
                                     [--json benchmarks/results/rl.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path


def _planner_path(spec: str | None, tmp: Path) -> str:
    if spec:
        return spec[len("ckpt:"):] if spec.startswith("ckpt:") else spec
    from robosteer.planners.tiny import TinyConfig, TinyPlanner

    path = tmp / "fresh"
    TinyPlanner(TinyConfig(constrained=True)).save(path)
    return str(path)


def shared_memory_comparison(init: str, groups: int, k: int, steps: int, task: str, tmp: Path) -> dict:
    from robosteer.planners.tiny import TinyPlanner

    grpo_steps(init, groups, k, 1, task, tmp / "warm-up")  # first-use costs (imports, allocator) out of both
    out = {}
    for mode in ("per_request", "shared"):
        TinyPlanner.share_memory = mode == "shared"
        try:
            out[mode] = grpo_steps(init, groups, k, steps, task, tmp / f"run-{mode}")
        finally:
            TinyPlanner.share_memory = True
    out["speedup_step"] = out["per_request"]["time_step_s"] / out["shared"]["time_step_s"]
    out["same_rewards"] = out["per_request"]["rewards"] == out["shared"]["rewards"]
    return out


def frame_cache_comparison(init: str, groups: int, k: int, steps: int, task: str, tmp: Path) -> dict:
    from robosteer.planners.tiny import TinyPlanner

    out = {}
    for freeze in ("none", "memory"):
        row = {}
        for mode in ("rebuild", "cached"):
            TinyPlanner.cache_frames = mode == "cached"
            try:
                row[mode] = grpo_steps(init, groups, k, steps, task, tmp / f"cache-{freeze}-{mode}", freeze=freeze,
                                       temperature=0.7)
            finally:
                TinyPlanner.cache_frames = True
        row["speedup_step"] = row["rebuild"]["time_step_s"] / row["cached"]["time_step_s"]
        row["speedup_generate"] = row["rebuild"]["time_generate_s"] / row["cached"]["time_generate_s"]
        row["speedup_learn"] = row["rebuild"]["time_learn_s"] / row["cached"]["time_learn_s"]
        row["same_rewards"] = row["rebuild"]["rewards"] == row["cached"]["rewards"]
        out[f"freeze_{freeze}"] = row
    return out


def downsample_comparison(n: int = 500) -> dict:
    import numpy as np

    from robosteer.planners.prompt import downsample

    def plain(image, size):  # the version it replaced
        f = image.shape[0] // size
        total = image.reshape(size, f, size, f, 3).sum(axis=(1, 3), dtype=np.uint32)
        return ((total + (f * f) // 2) // (f * f)).astype(np.uint8)

    frames = np.random.default_rng(0).integers(0, 256, (n, 256, 256, 3), dtype=np.uint8)
    out, pooled = {}, {}
    for name, fn in (("plain", plain), ("strided", downsample)):
        t0 = time.perf_counter()
        pooled[name] = [fn(f, 64) for f in frames]
        out[name] = {"ms_per_frame": (time.perf_counter() - t0) / n * 1e3}
    out["same"] = all((a == b).all() for a, b in zip(pooled["plain"], pooled["strided"]))
    out["speedup"] = out["plain"]["ms_per_frame"] / out["strided"]["ms_per_frame"]
    return out


def grpo_steps(init: str, groups: int, k: int, steps: int, task: str, out: Path, **kw) -> dict:
    from robosteer.rl.config import RLConfig
    from robosteer.rl.trainer import train_rl

    cfg = RLConfig(algo="grpo", init=f"ckpt:{init}", task=task, steps=steps, group_size=k, groups_per_step=groups,
                   max_groups_drawn=groups, eval_every=0, save_every=steps, device="cpu", **kw)
    t0 = time.perf_counter()
    train_rl(cfg, out)
    wall = time.perf_counter() - t0
    ms = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    ms = [m for m in ms if "reward_mean" in m]
    keys = ("time_env_s", "time_generate_s", "time_learn_s", "time_step_s")
    return {"groups": groups, "group_size": k, "steps": len(ms), "wall_s": wall,
            **{k_: sum(m[k_] for m in ms) / len(ms) for k_ in keys},
            "episodes_per_step": groups * k, "planner_calls_per_step": sum(m["planner_calls"] for m in ms) / len(ms),
            "rewards": [m["rewards"] for m in ms]}


def driver_comparison(init: str, n: int, task: str) -> dict:
    from robosteer.planners.base import load_planner
    from robosteer.rollout import RolloutConfig, RolloutStats, rollout

    planner = load_planner(init)
    cfg = RolloutConfig(sample=True)
    seeds = list(range(n))
    sample_seeds = [1000 + s for s in seeds]
    rollout(task, seeds[:2], planner, cfg, sample_seeds=sample_seeds[:2])  # warm-up
    out = {}
    for mode in ("batched", "per_episode"):
        stats = RolloutStats()
        t0 = time.perf_counter()
        if mode == "batched":
            res = rollout(task, seeds, planner, cfg, stats=stats, sample_seeds=sample_seeds)
        else:
            res = [rollout(task, [s], planner, cfg, stats=stats, sample_seeds=[ss])[0]
                   for s, ss in zip(seeds, sample_seeds)]
        wall = time.perf_counter() - t0
        out[mode] = {"episodes": n, "wall_s": wall, "episodes_per_s": n / wall,
                     "generate_calls": stats.planner_calls, "requests": stats.planner_requests,
                     "generate_s": stats.generate_s, "mean_progress": sum(r.progress for r in res) / n}
    out["speedup"] = out["per_episode"]["wall_s"] / out["batched"]["wall_s"]
    out["same_outcomes"] = out["batched"]["mean_progress"] == out["per_episode"]["mean_progress"]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--planner", default=None)
    ap.add_argument("--task", default="ButtonUnmaskSwap")
    ap.add_argument("--groups", type=int, default=8)
    ap.add_argument("--group-size", type=int, default=8)
    ap.add_argument("--steps", type=int, default=2)
    ap.add_argument("--episodes", type=int, default=64, help="episodes for the driver comparison")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    import torch

    with tempfile.TemporaryDirectory() as t:
        init = _planner_path(a.planner, Path(t))
        shared = shared_memory_comparison(init, a.groups, a.group_size, a.steps, a.task, Path(t))
        cache = frame_cache_comparison(init, a.groups, a.group_size, a.steps, a.task, Path(t))
        step = shared["shared"]
        drv = driver_comparison(init, a.episodes, a.task)
        pool = downsample_comparison()
    res = {"benchmark": "rl", "planner": a.planner or "fresh tiny (constrained)", "task": a.task,
           "grpo_step": step, "shared_memory": shared, "frame_cache": cache, "downsample": pool, "driver": drv, "torch_threads": torch.get_num_threads(),
           "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
                       "torch": torch.__version__}}
    print(f"GRPO step (K={a.group_size}, B={a.groups}): {step['time_step_s']:.1f}s = env {step['time_env_s']:.1f}s"
          f" + generate {step['time_generate_s']:.1f}s + learn {step['time_learn_s']:.1f}s")
    pr = shared["per_request"]
    print(f"  memory once per request (before): {pr['time_step_s']:.1f}s = env {pr['time_env_s']:.1f}s + generate "
          f"{pr['time_generate_s']:.1f}s + learn {pr['time_learn_s']:.1f}s: shared {shared['speedup_step']:.2f}x; "
          f"same rewards: {shared['same_rewards']}")
    for name, row in cache.items():
        c, r = row["cached"], row["rebuild"]
        print(f"  {name}, temperature 0.7: frames cached {c['time_step_s']:.1f}s (generate {c['time_generate_s']:.1f}s,"
              f" learn {c['time_learn_s']:.1f}s) vs rebuilt {r['time_step_s']:.1f}s (generate "
              f"{r['time_generate_s']:.1f}s, learn {r['time_learn_s']:.1f}s): {row['speedup_step']:.2f}x; "
              f"same rewards: {row['same_rewards']}")
    print(f"frame pooling 256->64: {pool['plain']['ms_per_frame']:.2f} ms -> {pool['strided']['ms_per_frame']:.2f} ms "
          f"({pool['speedup']:.1f}x), same pixels: {pool['same']}")
    print(f"driver, {a.episodes} sampled episodes: batched {drv['batched']['wall_s']:.1f}s "
          f"({drv['batched']['generate_calls']} generate calls) vs one call per episode "
          f"{drv['per_episode']['wall_s']:.1f}s ({drv['per_episode']['generate_calls']} calls): "
          f"{drv['speedup']:.1f}x; same outcomes: {drv['same_outcomes']}")
    if a.json:
        p = Path(a.json)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(res, indent=2) + "\n")
        print(f"wrote {p}")


if __name__ == "__main__":
    main()
