"""Evaluation of a token-action policy on a goal suite (MemTable-Goal by default): tasks x initial states x trials.

Every (task, state, trial) episode has its own seed (:func:`trial_seed`), so two policies evaluated on the
same triples meet the same chance events and their outcomes pair up for an exact McNemar test
(``robosteer compare``). Results carry Wilson intervals per task and overall, and every episode's outcome.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from robosteer.eval.stats import wilson
from robosteer.vla.rollout import run_policy
from robosteer.envs.suites import MEMTABLE, Suite


def trial_seed(task: int, state: int, trial: int, suite: Suite = MEMTABLE) -> int:
    return suite.state_seed(task, state) * 1000 + int(trial)


def episode_key(task: int, state: int, trial: int, suite: Suite = MEMTABLE) -> str:
    return f"{suite.task_names[task]}/{state}/{trial}"


def evaluate_policy(policy: Any, tasks: list[int], states: list[int], trials: int = 1, sample: bool = True,
                    temperature: float = 1.0, batch: int | None = None, progress: bool = False,
                    suite: Suite = MEMTABLE, distributed: bool = False) -> dict[str, Any]:
    """Outcomes of ``tasks x states x trials`` episodes, in batches of ``batch`` episodes stepped together
    (default: the suite's). ``distributed``: called by every rank of a torchrun job, each running its share of
    the episodes (an episode's seed is its own, so the outcomes are those of one process)."""
    from robosteer import dist

    batch = batch or suite.batch
    every = [(t, s, k) for t in tasks for s in states for k in range(trials)]
    triples = [every[i] for i in dist.world().shard(len(every))] if distributed else every
    outcomes: dict[str, bool] = {}
    steps: dict[str, int] = {}
    bar = None
    if progress:
        from robosteer.progress import Bar

        bar = Bar(len(triples), "vla eval", "ep")
    for lo in range(0, len(triples), batch):
        chunk = triples[lo: lo + batch]
        seeds = [trial_seed(*c, suite=suite) for c in chunk]
        env = suite.make_env([c[0] for c in chunk], [c[1] for c in chunk], noise_seeds=seeds)
        try:
            ep = run_policy(env, policy, seeds, sample=sample, temperature=temperature)
        finally:
            env.close()
        for c, ok, n in zip(chunk, ep.success.tolist(), ep.steps.tolist()):
            key = episode_key(*c, suite=suite)
            outcomes[key], steps[key] = bool(ok), int(n)
        if bar is not None:
            bar.update(len(chunk))
    if bar is not None:
        bar.close()
    if distributed:  # every rank's outcomes, in the order one process finds them
        merged_o = {k: v for part in dist.gather(outcomes) for k, v in part.items()}
        merged_s = {k: v for part in dist.gather(steps) for k, v in part.items()}
        keys = [episode_key(*c, suite=suite) for c in every]
        outcomes, steps = {k: merged_o[k] for k in keys}, {k: merged_s[k] for k in keys}
    return summarize(outcomes, {"suite": suite.name, "task_ids": tasks, "states": states, "trials": trials,
                                "sample": sample, "temperature": temperature}, steps, suite)


def summarize(outcomes: dict[str, bool], meta: dict[str, Any], steps: dict[str, int] | None = None,
              suite: Suite = MEMTABLE) -> dict[str, Any]:
    """Per-task rows (Wilson intervals, outcomes keyed ``state/trial``) and the overall rate, in the layout
    ``robosteer compare`` reads (``tasks``: rows with ``task`` and ``outcomes``)."""
    steps = steps or {}
    names = list(suite.task_names)
    per_task: dict[str, dict[str, bool]] = {}
    for key, ok in outcomes.items():
        name, rest = key.split("/", 1)
        per_task.setdefault(name, {})[rest] = bool(ok)
    rows = []
    for name, oks in per_task.items():
        k, n = sum(oks.values()), len(oks)
        lo, hi = wilson(k, n)
        i = names.index(name) if name in names else -1
        rows.append({"task": name, "id": i, "instruction": suite.instructions[i] if i >= 0 else "",
                     "successes": k, "episodes": n, "rate": k / n, "ci95": [lo, hi], "outcomes": oks,
                     "steps": {r: steps[f"{name}/{r}"] for r in oks if f"{name}/{r}" in steps}})
    k, n = sum(outcomes.values()), len(outcomes)
    lo, hi = wilson(k, n)
    return {**meta, "successes": k, "episodes": n, "rate": k / max(n, 1), "ci95": [lo, hi], "tasks": rows}


def task_table(result: dict[str, Any]) -> str:
    """Markdown: the per-task table, sorted by success rate (the layout of table 5 of "Lightweight Adaptation
    of Pretrained Robot Manipulation Systems")."""
    lines = ["| task id | task | SR | 95% Wilson CI | episodes |", "|---|---|---|---|---|"]
    for r in sorted(result["tasks"], key=lambda r: -r["rate"]):
        lines.append(f"| {r['id']} | {r['instruction']} | {r['rate']:.0%} | [{r['ci95'][0]:.1%}, {r['ci95'][1]:.1%}] "
                     f"| {r['episodes']} |")
    lines.append(f"| | **overall** | **{result['rate']:.1%}** | [{result['ci95'][0]:.1%}, {result['ci95'][1]:.1%}] "
                 f"| {result['episodes']} |")
    return "\n".join(lines) + "\n"


def write_eval(result: dict[str, Any], path: str | Path) -> Path:
    """``path`` (JSON) in the layout ``robosteer compare`` reads (``outcomes``: key -> bool)."""
    from robosteer.runs import environment

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({**result, "provenance": result.get("provenance") or environment()}, indent=1) + "\n")
    return path


def per_state_outcomes(result: dict[str, Any], task: str | None = None) -> dict[int, list[bool]]:
    """state -> its trials' outcomes, for ``task`` (default: the first task evaluated)."""
    row = next(r for r in result["tasks"] if task is None or r["task"] == task)
    out: dict[int, list[bool]] = {}
    for key, ok in row["outcomes"].items():
        out.setdefault(int(key.split("/")[0]), []).append(bool(ok))
    return dict(sorted(out.items()))


__all__ = ["episode_key", "evaluate_policy", "per_state_outcomes", "summarize", "task_table", "trial_seed",
           "write_eval"]
