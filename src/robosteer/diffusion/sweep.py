"""The blend-weight and re-noise sweep (``robosteer video sweep``; "Lightweight Adaptation of Pretrained Robot
Manipulation Systems", section 3.3 and table 3 / figure 3): bidirectional DDIM over lambda x rho, plain DDIM
(lambda = 1) beside it on the same states, a heat map of success and the lambda curve at one rho.

Every condition runs the same episodes from the same initial noise, so each cell pairs with plain DDIM
(exact McNemar p in the JSON).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import numpy as np

from robosteer.diffusion.evaluate import evaluate_video
from robosteer.diffusion.sample import SamplerSpec
from robosteer.eval.stats import paired

LAMBDAS = (0.1, 0.3, 0.5, 0.7, 0.9)
RHOS = (0.0, 0.3, 0.5, 0.7, 1.0)


def _outcomes(res: dict[str, Any]) -> dict[str, bool]:
    return {f"{t['task']}/{e['seed']}": bool(e["success"]) for t in res["tasks"] for e in t["per_episode"]}


def run_sweep(model: Any, tasks: list[Any], states: list[int], goal: str = "sim", goal_embed: bool = False,
              lambdas: tuple[float, ...] = LAMBDAS, rhos: tuple[float, ...] = RHOS, replan: str = "none",
              steps: int = 10, log: Callable[[str], None] | None = None, selection: bool = False,
              evaluate: "Callable[[SamplerSpec, str], dict[str, Any]] | None" = None) -> dict[str, Any]:
    """Plain DDIM, then every (lambda, rho); each cell's success, Wilson interval and paired p against DDIM.
    ``selection``: ``states`` are training states (a sweep that chooses settings for a later evaluation).
    ``evaluate(spec, goal) -> result``: where the episodes run (default: MemTable-Goal's ``tasks`` x
    ``states`` through :func:`~robosteer.diffusion.evaluate.evaluate_video`; MetaWorld passes its grid)."""
    if evaluate is None:
        def evaluate(spec: SamplerSpec, g: str) -> dict[str, Any]:
            return evaluate_video(model, tasks, states, spec, goal=g, replan=replan, selection=selection)

    base = evaluate(SamplerSpec("ddim", steps=steps), "none")
    ob = _outcomes(base)
    cells = []
    for lam in lambdas:
        for rho in rhos:
            spec = SamplerSpec("bidir", lam=lam, rho=rho, goal_embed="backward" if goal_embed else "none", steps=steps)
            res = evaluate(spec, goal)
            p = paired(_outcomes(res), ob)
            cells.append({"lam": lam, "rho": rho, "success": res["success"], "ci95": res["ci95"],
                          "valid_episodes": res["valid_episodes"], "episodes": res["episodes"],
                          "only_bidir": p["only_a"], "only_ddim": p["only_b"], "p_mcnemar": p["p_mcnemar"]})
            if log is not None:
                log(f"lambda {lam:g} rho {rho:g}: {res['success']:.3f} (ddim {base['success']:.3f}, p {p['p_mcnemar']:.2g})")
    return {"ddim": {"success": base["success"], "ci95": base["ci95"], "episodes": base["episodes"],
                     "valid_episodes": base["valid_episodes"]},
            "goal": goal, "goal_embed": goal_embed, "replan": replan, "steps": steps,
            "tasks": [t["task"] for t in base["tasks"]], "states": list(states), "cells": cells,
            "lambdas": list(lambdas), "rhos": list(rhos)}


def best_cell(sweep: dict[str, Any]) -> dict[str, Any]:
    """The cell of highest success (ties: the larger lambda, closer to plain DDIM)."""
    return max(sweep["cells"], key=lambda c: (c["success"], c["lam"], -c["rho"]))


def plot_sweep(sweep: dict[str, Any], folder: str | Path, rho_curve: float = 1.0) -> list[Path]:
    """``heatmap.png`` (success over lambda x rho) and ``lambda.png`` (success against lambda at ``rho_curve``,
    plain DDIM at lambda = 1), as the paper's figure 3 draws it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    lams, rhos = sweep["lambdas"], sweep["rhos"]
    grid = np.full((len(lams), len(rhos)), np.nan)
    for c in sweep["cells"]:
        grid[lams.index(c["lam"]), rhos.index(c["rho"])] = c["success"]
    fig, ax = plt.subplots(figsize=(5, 4))
    im = ax.imshow(grid, origin="lower", cmap="viridis", vmin=0, vmax=max(1e-6, float(np.nanmax(grid)),
                                                                             sweep["ddim"]["success"]))
    ax.set_xticks(range(len(rhos)), [f"{r:g}" for r in rhos])
    ax.set_yticks(range(len(lams)), [f"{v:g}" for v in lams])
    ax.set_xlabel("rho (re-noise)")
    ax.set_ylabel("lambda (forward weight)")
    for a in range(len(lams)):
        for b in range(len(rhos)):
            if np.isfinite(grid[a, b]):
                ax.text(b, a, f"{grid[a, b]:.2f}", ha="center", va="center", color="w", fontsize=8)
    ax.set_title(f"bidirectional success (plain DDIM {sweep['ddim']['success']:.2f})")
    fig.colorbar(im, ax=ax)
    fig.tight_layout()
    heat = folder / "heatmap.png"
    fig.savefig(heat, dpi=120)
    plt.close(fig)
    curve = sorted((c for c in sweep["cells"] if abs(c["rho"] - rho_curve) < 1e-9), key=lambda c: c["lam"])
    title = f"lambda sweep, rho = {rho_curve:g}" + (", goal embedding" if sweep["goal_embed"] else ", no goal embedding")
    lam_png = plot_lambda([(c["lam"], c["success"], c["ci95"]) for c in curve], sweep["ddim"], folder / "lambda.png",
                          title)
    return [heat, lam_png]


def plot_lambda(points: list[tuple[float, float, list[float]]], ddim: dict[str, Any], path: str | Path,
                title: str) -> Path:
    """Success against lambda (``(lambda, success, ci95)`` points) with plain DDIM at lambda = 1 and as a dashed
    line: the paper's figure 3."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5))
    xs = [x for x, _, _ in points] + [1.0]
    ys = [y for _, y, _ in points] + [ddim["success"]]
    lo = [c[0] for _, _, c in points] + [ddim["ci95"][0]]
    hi = [c[1] for _, _, c in points] + [ddim["ci95"][1]]
    ax.fill_between(xs, lo, hi, alpha=0.2, label="95% CI (Wilson)")
    ax.plot(xs, ys, "o-")
    ax.axhline(ddim["success"], ls="--", color="gray", label="plain DDIM (lambda = 1)")
    ax.set(xlabel="lambda (weight of the forward pass)", ylabel="success", title=title, ylim=(-0.02, 1.02))
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_sweep(sweep: dict[str, Any], folder: str | Path) -> Path:
    from robosteer.eval.evaluator import write_json

    path = Path(folder) / "sweep.json"
    write_json(path, sweep)
    return path


__all__ = ["LAMBDAS", "RHOS", "best_cell", "plot_lambda", "plot_sweep", "run_sweep", "write_sweep"]
