"""Ray rollout workers against the local driver, side by side in one run (the same seeds, planner here).

For each env: the local driver, then 1 and 2 Ray workers (a warm-up call first, not timed), wall time of the
same rollout, the speed-up of 2 workers over 1 and over the local driver, and whether the outcomes agree.

Usage: python benchmarks/bench_ray.py [--json benchmarks/results/ray.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))


def timed_rollout(task: str, seeds: list[int], workers: int) -> dict:
    from robosteer.planners import make_planner
    from robosteer.rollout import RolloutConfig, RolloutStats, rollout

    cfg = RolloutConfig(workers=workers)
    rollout(task, seeds[:2], make_planner("oracle"), cfg)  # warm-up: workers, scenes, imports
    stats = RolloutStats()
    t0 = time.perf_counter()
    res = rollout(task, seeds, make_planner("oracle"), cfg, stats=stats)
    wall = time.perf_counter() - t0
    return {"workers": workers, "episodes": len(res), "successes": sum(r.success for r in res),
            "env_steps": stats.env_steps, "wall_s": wall, "env_steps_per_s": stats.env_steps / wall}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", default="benchmarks/results/ray.json")
    ap.add_argument("--maniskill-episodes", type=int, default=8)
    ap.add_argument("--memtable-episodes", type=int, default=256)
    a = ap.parse_args()
    import ray

    out: dict = {"machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "ray": ray.__version__}}
    for name, task, n in (("memtable", "ButtonUnmaskSwap", a.memtable_episodes),
                          ("maniskill", "maniskill/ButtonUnmask", a.maniskill_episodes)):
        seeds = list(range(20260601, 20260601 + n))
        try:
            rows = [timed_rollout(task, seeds, w) for w in (0, 1, 2)]
        except Exception as e:  # a simulator that is not installed: say so, keep the rest
            out[name] = {"skipped": f"{type(e).__name__}: {str(e)[:160]}"}
            continue
        same = len({(r["successes"], r["env_steps"]) for r in rows}) == 1
        out[name] = {"task": task, "rows": rows, "same_outcomes": same,
                     "speedup_2_over_1": rows[1]["wall_s"] / rows[2]["wall_s"],
                     "speedup_2_over_local": rows[0]["wall_s"] / rows[2]["wall_s"]}
        for r in rows:
            print(f"{task:24s} workers={r['workers']} {r['episodes']} episodes {r['wall_s']:7.2f}s "
                  f"{r['env_steps_per_s']:9,.0f} env-steps/s  successes {r['successes']}", flush=True)
        print(f"  2 workers over 1: x{out[name]['speedup_2_over_1']:.2f}; over local: "
              f"x{out[name]['speedup_2_over_local']:.2f}; same outcomes: {same}")
    p = Path(a.json)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {p}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
