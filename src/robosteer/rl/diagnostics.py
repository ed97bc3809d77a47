"""Is an RL step signal or noise? Gradient agreement across independent batches.

``gradient_cosines`` draws ``n`` batches exactly as the trainer would (``collect_groups`` for ``n`` step
seeds), computes each batch's policy gradient without stepping, and returns the pairwise cosines. Near 0:
the batch is too small for its reward noise, and an Adam step (about ``lr`` per parameter whatever the
gradient's size) is a random walk. ``tokens="coarse"`` restricts the loss to the first digit of each subgoal
coordinate (which container is picked; tiny planner only): the part of the output the reward depends on.

``sft_gradient_cosines`` gives the same statistic for supervised batches of ``rows`` oracle-labelled rows of
one task: a yardstick for how many labelled rows an RL batch is worth.

Usage: python -m robosteer.rl.diagnostics --planner ckpt:runs/sft/last [--groups 4] [--group-size 8] [--n 4]
       [--temperature 0.7] [--freeze memory] [--tokens coarse] [--by-module] [--sft-data runs/sft-data --sft-rows 32,8]
"""

from __future__ import annotations

import argparse
import functools
import itertools
from typing import Any

import numpy as np
import torch

from robosteer.errors import RobosteerError, one_line
from robosteer.rl.config import RLConfig
from robosteer.rl.trainer import collect_groups, rl_step


def _flat_grad(params: list[torch.nn.Parameter]) -> torch.Tensor:
    return torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).flatten() for p in params])


def _pairwise(grads: list[torch.Tensor]) -> list[float]:
    return [float(torch.nn.functional.cosine_similarity(grads[i], grads[j], dim=0))
            for i, j in itertools.combinations(range(len(grads)), 2)]


@functools.lru_cache(maxsize=1)
def _coord_ids() -> tuple[frozenset[int], int, int, int, int]:
    from robosteer.planners.tokenizer import Tokenizer

    tok = Tokenizer()
    return (frozenset(tok.digit_ids), tok.ids[" <"], tok.ids[", "], tok.ids[">"],
            tok.ids['", "keyframe_positions": ['])


def coarse_digit_mask(seq: list[int]) -> list[float]:
    """1.0 at the first digit of each ``<y, x>`` number of the subgoal (tiny tokenizer), else 0.0."""
    digits, lt, comma, gt, kf = _coord_ids()
    out, inside, first, done = [], False, False, False
    for t in seq:
        done = done or t == kf
        if not done and t == lt:
            inside, first = True, True
        elif t in (comma, gt):
            first, inside = True, inside and t != gt
        elif inside and not done and t in digits:
            out.append(1.0 if first else 0.0)
            first = False
            continue
        out.append(0.0)
    return out


def gradient_cosines(planner: Any, cfg: RLConfig, n: int = 4, first_step: int = 1000,
                     tokens: str = "all") -> dict[str, Any]:
    if tokens not in ("all", "coarse"):
        raise RobosteerError(f"--tokens {tokens!r}: use all or coarse")
    from robosteer.planners.tiny import TinyPlanner

    if tokens == "coarse" and not isinstance(planner, TinyPlanner):
        raise RobosteerError("--tokens coarse reads the tiny planner's tokenizer; use --tokens all")
    orig = planner.token_stats

    def restricted(reqs: list, seqs: list[list[int]]) -> dict[str, torch.Tensor]:
        st = orig(reqs, seqs)
        m = torch.zeros_like(st["mask"])
        for i, s in enumerate(seqs):
            row = coarse_digit_mask(s)[: m.shape[1]]
            m[i, : len(row)] = torch.tensor(row)
        st["mask"] = st["mask"] * m
        return st

    grads, rewards = [], []
    params = planner.trainable_parameters()
    if tokens == "coarse":
        planner.token_stats = restricted
    try:
        for k in range(n):
            groups, info = collect_groups(planner, cfg, first_step + k)
            planner.model.train()
            for p in params:
                p.grad = None
            rl_step(planner, None, None, torch.optim.SGD(params, lr=0.0), None, groups, cfg)
            grads.append(_flat_grad(params))
            rewards.append(info["reward_mean"])
    finally:
        planner.__dict__.pop("token_stats", None)
    cos = _pairwise(grads)
    return {"pairwise_cosine": cos, "mean_cosine": sum(cos) / len(cos) if cos else 0.0,
            "grad_norms": [float(g.norm()) for g in grads], "reward_mean": rewards,
            "by_module": _by_module(planner, params, grads)}


def _module_of(name: str) -> str:
    """``blocks.2.xkv.weight`` -> ``blocks.2.xkv``; ``tok.weight`` -> ``tok``; peft prefixes dropped."""
    parts = [q for q in name.split(".") if q not in ("base_model", "model", "default")]
    parts = parts[:-1] or parts
    return ".".join(parts[:3] if parts[0] in ("blocks", "layers") else parts[:1])


def _by_module(planner: Any, params: list[torch.nn.Parameter], grads: list[torch.Tensor]) -> dict[str, Any]:
    """Mean pairwise cosine and parameter count of each module's slice of the flat gradients: where in the
    network the batches agree (a signal concentrated in a few modules is worth training alone)."""
    model = getattr(planner, "model", None)
    if model is None or len(grads) < 2:
        return {}
    names = {id(p): n for n, p in model.named_parameters()}
    spans: dict[str, list[tuple[int, int]]] = {}
    at = 0
    for p in params:
        spans.setdefault(_module_of(names.get(id(p), "?")), []).append((at, at + p.numel()))
        at += p.numel()
    out = {}
    for mod, sp in spans.items():
        sub = [torch.cat([g[a:b] for a, b in sp]) for g in grads]
        c = _pairwise(sub)
        out[mod] = {"params": sum(b - a for a, b in sp), "mean_cosine": sum(c) / len(c),
                    "grad_norm": float(sum(float(s.norm()) for s in sub) / len(sub))}
    return out


def sft_gradient_cosines(planner: Any, data: str, task: str, rows: int, n: int = 4, seed: int = 0) -> dict[str, Any]:
    """Pairwise cosines of the SFT loss gradient over ``n`` disjoint random batches of ``rows`` train rows
    of ``task`` from the dataset at ``data``."""
    from robosteer.sft.dataset import load_dataset
    from robosteer.sft.trainer import sft_loss

    ds = load_dataset(data, verify=False)
    idx = np.array([i for i, r in enumerate(ds.train.rows) if r.task == task])
    if len(idx) < rows * n:
        raise RobosteerError(f"{data}: {len(idx)} {task} rows, {rows * n} needed")
    pick = np.random.default_rng(seed).permutation(idx)
    params = planner.trainable_parameters()
    planner.model.train()
    grads = []
    for k in range(n):
        for p in params:
            p.grad = None
        loss, _ = sft_loss(planner, ds.train, pick[k * rows : (k + 1) * rows])
        loss.backward()
        grads.append(_flat_grad(params))
    cos = _pairwise(grads)
    return {"rows": rows, "pairwise_cosine": cos, "mean_cosine": sum(cos) / len(cos)}


def main() -> None:
    one_line(_main)


def _main() -> None:
    from robosteer.planners.base import load_planner

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--planner", required=True)
    ap.add_argument("--task", default="ButtonUnmaskSwap")
    ap.add_argument("--groups", type=int, default=4)
    ap.add_argument("--group-size", type=int, default=8)
    ap.add_argument("--n", type=int, default=4)
    ap.add_argument("--temperature", type=float, default=1.0)
    ap.add_argument("--freeze", default="none")
    ap.add_argument("--tokens", default="all", help="all | coarse (first digit of each coordinate)")
    ap.add_argument("--sft-data", default="", help="also: SFT gradient cosines on this dataset's rows")
    ap.add_argument("--sft-rows", default="32,8")
    ap.add_argument("--by-module", action="store_true", help="also: the RL cosines of each module's gradient")
    ap.add_argument("--json", default=None, help="write the figures (and how they were made) here")
    a = ap.parse_args()
    cfg = RLConfig(init=a.planner, task=a.task, group_size=a.group_size, groups_per_step=a.groups,
                   temperature=a.temperature)
    sizes = [x.strip() for x in a.sft_rows.split(",") if x.strip()] if a.sft_data else []
    if not all(x.isdigit() and int(x) > 0 for x in sizes):
        raise RobosteerError(f"--sft-rows {a.sft_rows!r}: a comma list of positive integers, e.g. 32,8")
    if a.sft_data:  # fail before the RL batches are drawn, not after
        from robosteer.sft.dataset import load_dataset

        load_dataset(a.sft_data, verify=False)
    planner = load_planner(a.planner).freeze(a.freeze)
    out = gradient_cosines(planner, cfg, a.n, tokens=a.tokens)
    print(f"RL ({a.groups} groups x {a.group_size}, tokens {a.tokens}) pairwise gradient cosines:",
          " ".join(f"{c:+.3f}" for c in out["pairwise_cosine"]),
          f"(mean {out['mean_cosine']:+.3f}); gradient norms:", " ".join(f"{g:.3f}" for g in out["grad_norms"]))
    if a.by_module:
        for mod, r in sorted(out["by_module"].items(), key=lambda kv: -kv[1]["mean_cosine"]):
            print(f"  {mod:<18} {r['params']:>8} params  mean cosine {r['mean_cosine']:+.3f}  "
                  f"mean |g| {r['grad_norm']:.4f}")
    sft = {}
    for rows in sizes:
        s = sft_gradient_cosines(planner, a.sft_data, a.task, int(rows), a.n)
        sft[rows] = {"pairwise_cosine": s["pairwise_cosine"], "mean_cosine": s["mean_cosine"]}
        print(f"SFT ({rows} rows) pairwise gradient cosines:", " ".join(f"{c:+.3f}" for c in s["pairwise_cosine"]),
              f"(mean {s['mean_cosine']:+.3f})")
    if a.json:
        from robosteer.eval.evaluator import write_json
        from robosteer.runs import environment

        write_json(a.json, {"planner": a.planner, "task": a.task, "groups": a.groups, "group_size": a.group_size,
                            "n": a.n, "temperature": a.temperature, "freeze": a.freeze, "tokens": a.tokens,
                            **out, "sft": sft, "provenance": environment()})
        print(f"wrote {a.json}")


if __name__ == "__main__":
    main()
