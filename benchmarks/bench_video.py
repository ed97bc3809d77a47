"""Generated videos per second from the video planner, batched against one at a time, per sampler.

For each sampler (plain DDIM; bidirectional DDIM, eqs. 1-3; ViBiD) the same ``--videos`` condition frames are
sampled once as one batch of ``--videos`` and once one video at a time, with the same per-video seeds. The
bidirectional sampler costs three model evaluations per step (forward and backward in one batched call, then
the noise estimate at the re-noised blend: two calls) and ViBiD four (two calls of two); the ratio of each to
plain DDIM inside one run is the figure to trust. Batched outputs are checked against the one-at-a-time ones.

The model is the ``default`` preset's shape (random weights unless ``--model`` names a trained run: the cost
does not depend on the weights).

Usage: python benchmarks/bench_video.py [--model RUN] [--videos 64] [--sequential 8] [--steps 10] [--threads 2]
                                        [--device cpu] [--json benchmarks/results/video.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np


def _model(path: str | None, device: str):
    from robosteer.diffusion.config import video_preset
    from robosteer.diffusion.model import VideoPlanner, resolve_model
    from robosteer.diffusion.train import build_model
    from robosteer.envs.suites import get_suite

    if path:
        return VideoPlanner.load(resolve_model(path)).to(device).eval()
    cfg = video_preset("default")
    suite = get_suite("memtable")
    return build_model(cfg, suite, list(range(10))).to(device).eval()


def timed(model, spec, frames, goals, instr, seeds, sync) -> tuple[float, np.ndarray]:
    from robosteer.diffusion.sample import generate

    sync()
    t0 = time.perf_counter()
    out = generate(model, instr, frames, spec, seeds, goals=goals, chunk=len(frames))
    sync()
    return time.perf_counter() - t0, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=None, help="A video run or model folder (default: random weights).")
    ap.add_argument("--videos", type=int, default=64)
    ap.add_argument("--sequential", type=int, default=8, help="How many of the videos the one-at-a-time run repeats.")
    ap.add_argument("--steps", type=int, default=10, help="DDIM sampling steps.")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--json", default="benchmarks/results/video.json")
    args = ap.parse_args()
    import torch

    from robosteer.diffusion.sample import SamplerSpec
    from robosteer.envs.memtable.goal import GOAL_TASKS, TASK_NAMES, GoalEnv

    torch.set_num_threads(args.threads)
    cuda = args.device.startswith("cuda")

    def sync() -> None:
        if cuda:
            torch.cuda.synchronize()

    model = _model(args.model, args.device)
    s = model.spec
    n = args.videos
    ids = [TASK_NAMES.index(s.tasks[i % len(s.tasks)]) for i in range(n)]
    frames = GoalEnv(ids, list(range(1000, 1000 + n)), size=s.size, resample="area").observe(np.arange(n))
    goals = frames[::-1].copy()  # any frames of the right size: the cost does not depend on them
    instr = [GOAL_TASKS[i].instruction for i in ids]
    seeds = list(range(n))
    samplers = [SamplerSpec("ddim", steps=args.steps),
                SamplerSpec("bidir", lam=0.5, rho=1.0, goal_embed="backward", steps=args.steps),
                SamplerSpec("vibid", cfg_scale=1.5, goal_embed="backward", steps=args.steps)]
    timed(model, samplers[0], frames[:2], goals[:2], instr[:2], seeds[:2], sync)  # warm-up
    rows = []
    k = min(args.sequential, n)
    for spec in samplers:
        tb, out_b = timed(model, spec, frames, goals, instr, seeds, sync)
        seq = [timed(model, spec, frames[i:i + 1], goals[i:i + 1], instr[i:i + 1], seeds[i:i + 1], sync)
               for i in range(k)]
        ts = sum(t for t, _ in seq)
        diff = max(int(np.abs(out_b[i].astype(int) - seq[i][1][0].astype(int)).max()) for i in range(k))
        rows.append({"sampler": spec.label(), "batched": {"videos": n, "seconds": tb, "videos_per_s": n / tb},
                     "sequential": {"videos": k, "seconds": ts, "videos_per_s": k / ts},
                     "speedup": (n / tb) / (k / ts), "max_pixel_difference": diff})
    base = rows[0]["batched"]["seconds"]
    for r in rows:
        r["batched_cost_vs_ddim"] = r["batched"]["seconds"] / base
    out = {"benchmark": "video planner sampling", "videos": n, "steps": args.steps, "threads": args.threads,
           "device": args.device, "model": args.model or "default preset shape (random weights)",
           "frames": s.frames, "size": s.size, "parameters": int(sum(p.numel() for p in model.parameters())),
           "samplers": rows,
           "machine": {"cpu": platform.processor() or platform.machine(), "python": platform.python_version(),
                       "torch": torch.__version__, "diffusers": __import__("diffusers").__version__,
                       "gpu": torch.cuda.get_device_name() if cuda else None}}
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    for r in rows:
        print(f"{r['sampler']}: batched x{n} {r['batched']['videos_per_s']:.2f} videos/s, one at a time "
              f"{r['sequential']['videos_per_s']:.2f}/s ({r['speedup']:.1f}x); {r['batched_cost_vs_ddim']:.2f}x the "
              f"cost of plain DDIM; max pixel difference {r['max_pixel_difference']}")
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
