"""Is an RL step signal or noise? Gradient agreement across independent batches.

``gradient_cosines`` draws ``n`` batches exactly as the trainer would (``collect_groups`` for ``n`` step
seeds), computes each batch's policy gradient without stepping, and returns the pairwise cosines. Near 0:
the batch is too small for its reward noise, and an Adam step (about ``lr`` per parameter whatever the
gradient's size) is a random walk.

Usage: python -m robosteer.rl.diagnostics --planner ckpt:runs/sft/last [--groups 4] [--group-size 8] [--n 4]
"""

from __future__ import annotations

import argparse
from typing import Any

import torch

from robosteer.rl.trainer import RLConfig, collect_groups, rl_step


def gradient_cosines(planner: Any, cfg: RLConfig, n: int = 4, first_step: int = 1000) -> dict[str, Any]:
    grads, rewards = [], []
    params = planner.trainable_parameters()
    for k in range(n):
        groups, info = collect_groups(planner, cfg, first_step + k)
        planner.model.train()
        rl_step(planner, None, None, torch.optim.SGD(params, lr=0.0), None, groups, cfg)
        grads.append(torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).flatten() for p in params]))
        rewards.append(info["reward_mean"])
    cos = [float(torch.nn.functional.cosine_similarity(grads[i], grads[j], dim=0))
           for i in range(n) for j in range(i + 1, n)]
    return {"pairwise_cosine": cos, "mean_cosine": sum(cos) / len(cos) if cos else 0.0,
            "grad_norms": [float(g.norm()) for g in grads], "reward_mean": rewards}


def main() -> None:
    from robosteer.planners.base import load_planner

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--planner", required=True)
    ap.add_argument("--task", default="ButtonUnmaskSwap")
    ap.add_argument("--groups", type=int, default=4)
    ap.add_argument("--group-size", type=int, default=8)
    ap.add_argument("--n", type=int, default=4)
    a = ap.parse_args()
    cfg = RLConfig(init=a.planner, task=a.task, group_size=a.group_size, groups_per_step=a.groups,
                   max_groups_drawn=3 * a.groups)
    out = gradient_cosines(load_planner(a.planner), cfg, a.n)
    print("pairwise gradient cosines:", " ".join(f"{c:+.3f}" for c in out["pairwise_cosine"]),
          f"(mean {out['mean_cosine']:+.3f}); gradient norms:", " ".join(f"{g:.3f}" for g in out["grad_norms"]))


if __name__ == "__main__":
    main()
