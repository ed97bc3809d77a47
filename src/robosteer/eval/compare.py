"""Paired comparison of two evaluations on the same seeds: ``robosteer compare A.json B.json``.

Two planners evaluated on the same held-out seeds share each seed's task layout, so per-seed outcomes can be
paired: the episodes that succeed under one planner only carry the whole difference, and the exact McNemar test
asks whether those two counts differ by more than chance. Paired, a difference of a few points on 1,000 seeds is
often clear where the two Wilson intervals overlap.

Reads what ``robosteer eval --json`` writes (one task, or a suite with ``tasks``) and the demo's per-set
summaries under ``runs/NAME/evals`` (``outcomes``). Success is over all episodes: an invalid episode fails.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from robosteer.errors import RobosteerError
from robosteer.eval.stats import paired, wilson


def load_outcomes(path: str | Path) -> tuple[dict[str, bool], dict[str, Any]]:
    """``({"Task/seed": success}, header)`` from an evaluation JSON; header names the planner, memory, tasks."""
    p = Path(path)
    if not p.is_file():
        raise RobosteerError(f"{p}: no such evaluation file (write one with `robosteer eval ... --json {p}`)")
    try:
        d = json.loads(p.read_text())
    except ValueError as e:
        raise RobosteerError(f"{p}: not JSON ({e.msg} at line {e.lineno})") from None
    rows = d.get("tasks") if isinstance(d, dict) and "tasks" in d else [d]
    out: dict[str, bool] = {}
    for r in rows:
        if not isinstance(r, dict) or "task" not in r:
            raise RobosteerError(f"{p}: not an evaluation summary (no 'task')")
        if r.get("per_episode"):
            pairs = [(e["seed"], e["success"]) for e in r["per_episode"]]
        elif r.get("outcomes"):
            pairs = list(r["outcomes"].items())
        else:
            raise RobosteerError(f"{p}: {r['task']} holds no per-seed outcomes (evaluate again with this version)")
        out.update({f"{r['task']}/{s}": bool(v) for s, v in pairs})
    header = {"planner": d.get("planner", "?"), "memory": rows[0].get("memory", "?"),
              "tasks": sorted({r["task"] for r in rows})}
    return out, header


def compare_files(a: str | Path, b: str | Path, task: str | None = None) -> dict[str, Any]:
    """Pair the two evaluations on their common (task, seed) episodes (``task``: that task's only); refuses when
    they share none."""
    oa, ha = load_outcomes(a)
    ob, hb = load_outcomes(b)
    if task is not None:
        if task not in ha["tasks"] or task not in hb["tasks"]:
            raise RobosteerError(f"--task {task!r} is not in both evaluations (A: {', '.join(ha['tasks'])}; "
                                 f"B: {', '.join(hb['tasks'])})")
        oa = {k: v for k, v in oa.items() if k.startswith(task + "/")}
        ob = {k: v for k, v in ob.items() if k.startswith(task + "/")}
        ha, hb = {**ha, "tasks": [task]}, {**hb, "tasks": [task]}
    r = paired(oa, ob)
    if not r["n"]:
        raise RobosteerError(f"{a} and {b} share no (task, seed) episodes: evaluate both on the same task and seeds")
    ka, kb = r["both"] + r["only_a"], r["both"] + r["only_b"]
    return {"a": {"file": str(a), **ha, "successes": ka, "success": ka / r["n"], "ci95": list(wilson(ka, r["n"]))},
            "b": {"file": str(b), **hb, "successes": kb, "success": kb / r["n"], "ci95": list(wilson(kb, r["n"]))},
            "unpaired_a": len(oa) - r["n"], "unpaired_b": len(ob) - r["n"], **r}
