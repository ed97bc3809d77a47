"""``robosteer vla states``: the initial-state variance diagnostic of a policy on one goal task, written out.

Runs the policy on states x trials (each trial its own seed), then reports per-state success with Wilson
intervals, the intraclass correlation of the reward with the initial state, and the spread of an N-rollout
batch's success by chance alone (:mod:`robosteer.vla.diagnostic`), with a sorted bar plot (the layout of
figure 6 of "Lightweight Adaptation of Pretrained Robot Manipulation Systems").
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from robosteer.vla.diagnostic import batch_spread, per_state, variance_split
from robosteer.vla.evaluate import evaluate_policy, per_state_outcomes
from robosteer.envs.suites import MEMTABLE, Suite


def state_diagnostic(result: dict[str, Any], n_rollouts: int = 8, task: str | None = None) -> dict[str, Any]:
    """The diagnostic of one task's evaluation (``evaluate_policy`` over states x trials)."""
    outcomes = per_state_outcomes(result, task)
    rows = per_state(outcomes)
    rates = [r["rate"] for r in rows]
    return {"states": rows, "variance": variance_split(outcomes), "batch_spread": batch_spread(rates, n_rollouts),
            "state_min": min(rates), "state_max": max(rates)}


def plot_states(rows: list[dict], title: str, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 3.2))
    x = range(len(rows))
    rates = [r["rate"] for r in rows]
    err = [[r["rate"] - r["ci95"][0] for r in rows], [r["ci95"][1] - r["rate"] for r in rows]]
    ax.bar(x, rates, color="#4878a8", yerr=err, ecolor="#999", capsize=1.5)
    ax.set_xticks(list(x), [str(r["state"]) for r in rows], fontsize=6, rotation=90)
    ax.set_xlabel("initial state (sorted by success)")
    ax.set_ylabel("success rate")
    ax.set_ylim(0, 1)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_state_diagnostic(policy: Any, task: int, states: list[int], trials: int, n_rollouts: int,
                           temperature: float, out: str | Path, progress: bool = False,
                           suite: Suite = MEMTABLE) -> dict[str, Any]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    res = evaluate_policy(policy, [task], states, trials, sample=temperature > 0, temperature=temperature,
                          progress=progress, suite=suite)
    diag = state_diagnostic(res, n_rollouts)
    name = suite.task_names[task]
    full = {"task": name, "instruction": suite.instructions[task], "rate": res["rate"], "ci95": res["ci95"],
            "episodes": res["episodes"], "trials": trials, "temperature": temperature, **diag}
    (out / "states.json").write_text(json.dumps(full, indent=1) + "\n")
    v = diag["variance"]
    plot_states(diag["states"], f"{suite.instructions[task]}: per-state success ({len(states)} states x "
                f"{trials} trials), ICC {v['icc']:.2f}", out / "states.png")
    return full


__all__ = ["plot_states", "state_diagnostic", "write_state_diagnostic"]
