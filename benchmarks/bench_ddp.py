"""SFT and GRPO step time with 1 and N processes (torchrun, ``--devices N``), side by side in one run.

Each configuration ``PxT`` (P processes of T torch threads) runs the same ``robosteer sft train`` and
``robosteer train --algo grpo`` commands with the same global batch, in child processes, one after the other:

* SFT: the default tiny planner, 64 rows a step, on a small oracle dataset built here;
* GRPO: the study's settings (16 groups of 8 episodes, temperature 0.7, frame memory frozen). From a checkpoint
  (``--planner ckpt:PATH``) with DAPO's filtering (at most 48 groups drawn); from a fresh random planner
  (default), whose groups all have equal rewards, every group is kept (``--no-dynamic-sampling``) so each step
  runs the full learner.

Reported per configuration: the median step time (steps after the first two), the speed-up over the first
configuration (the baseline) and the per-core efficiency (speed-up / (cores used / baseline's cores)); and
the largest parameter difference between each configuration's final model and the baseline's, and whether
the GRPO rewards are identical (the same episodes for any number of processes).

Usage (CPU, this machine's two cores: one process of two threads against two of one):
    python benchmarks/bench_ddp.py [--configs 1x2,2x1] [--sft-steps 12] [--rl-steps 4] [--planner ckpt:PATH]
                                   [--json benchmarks/results/ddp_cpu.json]
GPUs (one process per GPU; needs a host with 4):
    python benchmarks/bench_ddp.py --device cuda --configs 1x1,2x1,4x1 --json benchmarks/results/ddp_gpu.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))


def _run(args: list[str], procs: int, threads: int) -> float:
    path = os.pathsep.join(x for x in (str(REPO / "src"), os.environ.get("PYTHONPATH", "")) if x)
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "PYTHONPATH": path}
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "robosteer", *args, "--devices", str(procs)], capture_output=True,
                       text=True, env=env)
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(args[:2])} with {procs} processes failed: {r.stderr.strip()[-800:]}")
    return time.perf_counter() - t0


def _metrics(run: Path) -> list[dict]:
    return [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines() if x]


def _median_after(xs: list[float], skip: int = 2) -> float:
    return statistics.median(xs[skip:] if len(xs) > skip else xs)


def _max_diff(a: Path, b: Path) -> float:
    from robosteer.planners.base import load_planner

    sa, sb = (load_planner(str(p / "last")).model.state_dict() for p in (a, b))
    return max(float((sa[k].float() - sb[k].float()).abs().max()) for k in sa)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--configs", default="1x2,2x1", help="PxT,...: P processes of T threads; the first is the baseline")
    ap.add_argument("--sft-steps", type=int, default=12)
    ap.add_argument("--rl-steps", type=int, default=4)
    ap.add_argument("--planner", default="", help="GRPO warm start ckpt:PATH (default: a fresh tiny planner)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--sections", default="sft,grpo")
    ap.add_argument("--json", default="benchmarks/results/ddp_cpu.json")
    a = ap.parse_args()
    import torch

    from robosteer.planners.tiny import TinyConfig, TinyPlanner
    from robosteer.sft.dataset import build_dataset

    try:
        configs = [tuple(int(x) for x in c.split("x")) for c in a.configs.split(",")]
        assert all(len(c) == 2 and min(c) >= 1 for c in configs)
    except (ValueError, AssertionError):
        raise SystemExit(f"--configs {a.configs!r}: expected PxT,... such as 1x2,2x1") from None
    sections = set(a.sections.split(","))
    out: dict = {"machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                             "python": platform.python_version(), "torch": torch.__version__, "device": a.device},
                 "configs": [f"{p}x{t}" for p, t in configs]}
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        if "sft" in sections:
            data = tmp / "data"
            build_dataset(data, ("ButtonUnmask", "ButtonUnmaskSwap"), episodes_per_task=40, val_episodes_per_task=4)
            rows = []
            for p, t in configs:
                run = tmp / f"sft-{p}x{t}"
                wall = _run(["sft", "train", "--data", str(data), "--out", str(run), "--steps", str(a.sft_steps),
                             "--batch-size", "64", "--eval-every", "0", "--save-every", str(a.sft_steps),
                             "--device", a.device], p, t)
                steps = [m["time/step_s"] for m in _metrics(run)]
                rows.append({"config": f"{p}x{t}", "processes": p, "threads": t, "step_s": _median_after(steps),
                             "wall_s": wall, "max_param_diff_vs_baseline": _max_diff(tmp / "sft-{}x{}".format(*configs[0]), run)})
                print(f"sft  {p}x{t}: {rows[-1]['step_s']:.3f} s/step", flush=True)
            out["sft"] = _ratios(rows)
        if "grpo" in sections:
            init = a.planner[len("ckpt:"):] if a.planner.startswith("ckpt:") else a.planner
            if not init:
                init = str(tmp / "fresh")
                TinyPlanner(TinyConfig(constrained=True)).save(init)
            rows, rewards = [], {}
            for p, t in configs:
                run = tmp / f"grpo-{p}x{t}"
                args = ["train", "--init", f"ckpt:{init}", "--out", str(run), "--algo", "grpo", "--steps",
                        str(a.rl_steps), "-k", "8", "--groups", "16", "--max-groups-drawn", "48", "--temperature",
                        "0.7", "--freeze", "memory", "--eval-every", "0", "--save-every", str(a.rl_steps),
                        "--device", a.device] + ([] if a.planner else ["--no-dynamic-sampling"])
                wall = _run(args, p, t)
                ms = _metrics(run)
                rewards[f"{p}x{t}"] = [m["rewards"] for m in ms if "rewards" in m]
                split = {k: _median_after([m[f"time_{k}_s"] for m in ms if f"time_{k}_s" in m], 1)
                         for k in ("step", "env", "generate", "learn")}
                rows.append({"config": f"{p}x{t}", "processes": p, "threads": t, "step_s": split["step"],
                             "split_s": split, "wall_s": wall,
                             "episodes_kept_per_step": statistics.median(m["groups_kept"] * 8 for m in ms if "groups_kept" in m),
                             "max_param_diff_vs_baseline": _max_diff(tmp / "grpo-{}x{}".format(*configs[0]), run)})
                print(f"grpo {p}x{t}: {rows[-1]['step_s']:.2f} s/step (env {split['env']:.2f}, generate "
                      f"{split['generate']:.2f}, learn {split['learn']:.2f}; rank 0's)", flush=True)
            base = rewards[out["configs"][0]]
            out["grpo"] = _ratios(rows)
            out["grpo_rewards_identical"] = {c: r == base for c, r in rewards.items()}
    path = Path(a.json)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {path}")
    return 0


def _ratios(rows: list[dict]) -> list[dict]:
    base = rows[0]
    for r in rows:
        r["speedup_vs_baseline"] = base["step_s"] / r["step_s"]
        cores = (r["processes"] * r["threads"]) / (base["processes"] * base["threads"])
        r["per_core_efficiency"] = r["speedup_vs_baseline"] / cores
    return rows


if __name__ == "__main__":
    sys.exit(main())
