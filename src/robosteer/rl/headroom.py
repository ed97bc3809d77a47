"""How much can RL lift a planner? What its own samples already reach, before any training.

GRPO can only reinforce what the policy samples: on a seed where the greedy planner fails, a group learns
something only if some of its samples succeed. ``headroom`` measures that on held-out seeds:

1. the greedy policy on every seed (success or not);
2. at each temperature, ``samples`` sampled episodes per seed (fixed sampling seeds: reproducible);
3. on the seeds the greedy policy fails: pass@k for k = 1, 2, 4, ... (the unbiased estimator of "Evaluating
   Large Language Models Trained on Code", section 2.1) and the share with at least one sampled success;
   on the seeds it solves: the share of samples that fail (what sampling costs there);
4. the share of informative groups: each seed's samples cut into groups of ``group_size`` (a GRPO group is K
   episodes of one seed), the share whose rewards are not all equal, for the dense progress reward and for
   binary success.

Usage: python -m robosteer.rl.headroom --planner ckpt:runs/sft/last [--task ButtonUnmaskSwap] [--seeds 400]
       [--split val] [--temperatures 0.7,1.0,1.3] [--samples 16] [--group-size 8] [--json headroom.json]
"""

from __future__ import annotations

import argparse
import math
import time
from typing import Any

import numpy as np

from robosteer.errors import RobosteerError, one_line


def pass_at_k(n: int, c: int, k: int) -> float:
    """Unbiased pass@k from ``n`` samples of which ``c`` succeed: ``1 - C(n - c, k) / C(n, k)``."""
    if not 0 <= c <= n or not 1 <= k <= n:
        raise ValueError(f"need 0 <= c <= n and 1 <= k <= n, got n={n} c={c} k={k}")
    if n - c < k:
        return 1.0
    return 1.0 - math.comb(n - c, k) / math.comb(n, k)


def _rollouts(planner: Any, task: str, seeds: list[int], sample_seeds: list[int] | None, temperature: float,
              difficulty: str | None, memory: str, chunk: int, bar: Any) -> list[Any]:
    from robosteer.memory.window import MemoryMode
    from robosteer.rollout import RolloutConfig, rollout

    cfg = RolloutConfig(memory=MemoryMode.parse(memory), sample=sample_seeds is not None, temperature=temperature)
    out: list[Any] = []
    for lo in range(0, len(seeds), chunk):
        part = seeds[lo: lo + chunk]
        ss = sample_seeds[lo: lo + chunk] if sample_seeds is not None else None
        out += rollout(task, part, planner, cfg, difficulty, sample_seeds=ss)
        if bar is not None:
            bar.update(len(part))
    return out


def headroom(planner: Any, task: str, seeds: list[int], temperatures: list[float], samples: int = 16,
             group_size: int = 8, difficulty: str | None = None, memory: str = "standard", chunk: int = 256,
             progress: bool = False) -> dict[str, Any]:
    """The greedy outcome of every seed, then ``samples`` sampled episodes per seed at each temperature; see
    the module's docstring for what is returned."""
    if samples < 1 or group_size < 2 or samples % group_size:
        raise RobosteerError(f"--samples ({samples}) must be a multiple of --group-size ({group_size} >= 2)")
    if not seeds or not temperatures or any(t <= 0 for t in temperatures):
        raise RobosteerError("need at least one seed and temperatures > 0")
    from robosteer.progress import Bar

    t0 = time.perf_counter()
    bar = Bar(len(seeds) * (1 + samples * len(temperatures)), f"headroom {task}", "ep") if progress else None
    greedy = {r.seed: bool(r.success) for r in _rollouts(planner, task, seeds, None, 1.0, difficulty, memory, chunk,
                                                         bar)}
    failing = [s for s in seeds if not greedy[s]]
    ks = [k for k in (1, 2, 4, 8, 16, 32, 64, 128) if k <= samples]
    rows = []
    for ti, temp in enumerate(temperatures):
        rng = np.random.default_rng([int(round(temp * 1000)), ti, 20261224])
        ep_seeds = [s for s in seeds for _ in range(samples)]
        sample_seeds = [int(x) for x in rng.integers(2**62, size=len(ep_seeds))]
        res = _rollouts(planner, task, ep_seeds, sample_seeds, temp, difficulty, memory, chunk, bar)
        succ = np.array([bool(r.success) for r in res]).reshape(len(seeds), samples)
        prog = np.array([float(r.progress) for r in res]).reshape(len(seeds), samples)
        fail_idx = [i for i, s in enumerate(seeds) if not greedy[s]]
        solved_idx = [i for i, s in enumerate(seeds) if greedy[s]]
        c_fail = succ[fail_idx].sum(1) if fail_idx else np.zeros(0, int)
        groups_p = prog.reshape(len(seeds), samples // group_size, group_size)
        groups_s = succ.reshape(len(seeds), samples // group_size, group_size)
        rows.append({
            "temperature": temp,
            "sampled_success": float(succ.mean()),
            "failing_seeds": len(fail_idx),
            "failing_pass_at_k": {str(k): float(np.mean([pass_at_k(samples, int(c), k) for c in c_fail]))
                                  if len(c_fail) else 0.0 for k in ks},
            "failing_ever_solved": float((c_fail > 0).mean()) if len(c_fail) else 0.0,
            "solved_seeds": len(solved_idx),
            "solved_sampled_failure": float(1.0 - succ[solved_idx].mean()) if solved_idx else 0.0,
            "informative_groups_progress": float((groups_p.std(-1) > 0).mean()),
            "informative_groups_success": float((groups_s.std(-1) > 0).mean()),
            "per_seed_successes": succ.sum(1).astype(int).tolist(),
        })
    if bar is not None:
        bar.close()
    return {"task": task, "seeds": [int(s) for s in seeds], "difficulty": difficulty, "memory": memory,
            "samples": samples, "group_size": group_size, "greedy_success": float(np.mean(list(greedy.values()))),
            "greedy": [greedy[s] for s in seeds], "failing": failing, "temperatures": rows,
            "wall_s": time.perf_counter() - t0}


def table(res: dict[str, Any]) -> str:
    """A markdown table of the result, one row per temperature."""
    ks = list(res["temperatures"][0]["failing_pass_at_k"]) if res["temperatures"] else []
    head = (["temperature", "sampled success"] + [f"pass@{k} (failing)" for k in ks]
            + ["failing ever solved", "solved seeds' sampled failures", "informative groups (progress / success)"])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in res["temperatures"]:
        cells = [f"{r['temperature']:g}", f"{r['sampled_success']:.3f}"]
        cells += [f"{r['failing_pass_at_k'][k]:.3f}" for k in ks]
        cells += [f"{r['failing_ever_solved']:.3f} of {r['failing_seeds']}", f"{r['solved_sampled_failure']:.3f}",
                  f"{r['informative_groups_progress']:.3f} / {r['informative_groups_success']:.3f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    one_line(_main)


def _main() -> None:
    from robosteer.envs.registry import SPLITS, get_task, split_seeds
    from robosteer.planners.base import make_planner

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--planner", required=True, help="ckpt:PATH, or oracle | memoryless | none")
    ap.add_argument("--task", default="ButtonUnmaskSwap")
    ap.add_argument("--difficulty", default=None)
    ap.add_argument("--split", default="val", choices=sorted(SPLITS))
    ap.add_argument("--seeds", type=int, default=400, help="the first N seeds of the split")
    ap.add_argument("--temperatures", default="0.7,1.0,1.3")
    ap.add_argument("--samples", type=int, default=16, help="sampled episodes per seed and temperature")
    ap.add_argument("--group-size", type=int, default=8)
    ap.add_argument("--device", default="auto")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    try:
        temps = [float(x) for x in a.temperatures.split(",") if x.strip()]
    except ValueError:
        raise RobosteerError(f"--temperatures {a.temperatures!r}: a comma list of numbers, e.g. 0.7,1.0") from None
    diff = get_task(a.task).check_difficulty(a.difficulty)
    from robosteer.runs import environment, resolve_device

    planner = make_planner(a.planner)
    dev = resolve_device(a.device)
    if hasattr(planner, "to"):
        planner.to(dev)
    res = headroom(planner, a.task, split_seeds(a.split, a.seeds), temps, a.samples, a.group_size, diff,
                   progress=True)
    res.update(planner=a.planner, split=a.split, provenance=environment(dev))
    print(f"{a.task} ({a.split} seeds, {a.seeds}): greedy success {res['greedy_success']:.3f}; "
          f"{len(res['failing'])} failing seeds; {a.samples} samples a seed and temperature; {res['wall_s']:.0f}s")
    print(table(res))
    if a.json:
        from robosteer.eval.evaluator import write_json

        write_json(a.json, res)
        print(f"wrote {a.json}")


if __name__ == "__main__":
    main()
