"""A study's results: evaluated conditions, aggregated over disjoint seed sets, and the evaluation cache."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from robosteer.eval.stats import mean_std, wilson


@dataclass
class Condition:
    """One evaluated row of a study."""

    name: str  # e.g. "grpo", "sft", "oracle"
    planner: str  # planner spec (oracle / ckpt:PATH)
    memory: str = "standard"
    sets: list[dict[str, Any]] = field(default_factory=list)  # one evaluation summary per seed set

    def aggregate(self) -> dict[str, Any]:
        """Mean +- std across the seed sets, a Wilson interval on the pooled episodes, merged counts and the
        per-seed outcomes the paired tests read."""
        per_set = [s["success_rate"] for s in self.sets]  # over valid episodes, as the paper reports
        per_set_all = [s["success_rate_all"] for s in self.sets]
        k = sum(s["successes"] for s in self.sets)
        n = sum(s["episodes"] for s in self.sets)
        nv = sum(s["valid_episodes"] for s in self.sets)
        kv = sum(round(s["success_rate"] * s["valid_episodes"]) for s in self.sets)
        m, sd = mean_std(per_set)
        ma, sda = mean_std(per_set_all)
        return {"name": self.name, "planner": self.planner, "memory": self.memory, "episodes": n,
                "valid_episodes": nv, "success_mean": m, "success_std": sd, "success_all_mean": ma,
                "success_all_std": sda, "pooled_success": kv / nv if nv else 0.0,
                "pooled_ci95": list(wilson(kv, nv)), "pooled_success_all": k / n if n else 0.0,
                "pooled_ci95_all": list(wilson(k, n)), "per_set": per_set,
                "mean_progress": sum(s["mean_progress"] * s["episodes"] for s in self.sets) / max(1, n),
                "invalid_outputs": merge_counts([s["invalid_outputs"] for s in self.sets]),
                "stage_funnel": merge_funnels([s.get("stage_funnel", []) for s in self.sets]),
                "outcomes": {k: v for s in self.sets for k, v in s.get("outcomes", {}).items()}}


def merge_counts(dicts: list[dict[str, int]]) -> dict[str, int]:
    out: dict[str, int] = {}
    for d in dicts:
        for k, v in d.items():
            out[k] = out.get(k, 0) + v
    return out


def merge_funnels(funnels: list[list[dict]]) -> list[dict]:
    rows: dict[int, dict] = {}
    for f in funnels:
        for r in f:
            row = rows.setdefault(r["stage"], {"stage": r["stage"], "verb": r.get("verb", ""), "driver": r["driver"],
                                               "reached": 0, "passed": 0})
            row["reached"] += r["reached"]
            row["passed"] += r["passed"]
    return [rows[k] for k in sorted(rows)]


def cached_eval(path: Path, spec: Any, planner: Any, cfg: Any) -> dict[str, Any]:
    """The evaluation summary at ``path``, or evaluate ``spec`` and write it there. Per-episode rows are cut
    down to ``outcomes`` (seed -> success over all episodes, an invalid one failing), which the paired tests
    read; a summary without outcomes is evaluated again (greedy, so the same numbers)."""
    from robosteer.eval.evaluator import evaluate, write_json

    if path.exists():
        res = json.loads(path.read_text())
        if "outcomes" in res:
            return res
    res = evaluate(spec, planner, cfg)
    res["outcomes"] = {str(r["seed"]): bool(r["success"]) for r in res.pop("per_episode")}
    write_json(path, res)
    return res


def evaluate_condition(c: Condition, task: str, sets: list[list[int]], out: Path, device: str = "cpu",
                       procs: int = 0) -> Condition:
    """Evaluate ``c`` greedily on every seed set (a set already written under ``out/evals`` is read back); a
    learned planner runs on ``device``, the envs in ``procs`` worker processes (0: here)."""
    from robosteer.eval.evaluator import EvalSpec
    from robosteer.memory.window import MemoryMode
    from robosteer.planners import make_planner
    from robosteer.rollout import RolloutConfig

    planner = make_planner(c.planner)
    if device != "cpu" and hasattr(planner, "to"):
        planner.to(device)
    cfg = RolloutConfig(memory=MemoryMode.parse(c.memory), procs=procs)
    for j, seeds in enumerate(sets):
        c.sets.append(cached_eval(out / "evals" / f"{c.name}-set{j}.json", EvalSpec(task, c.planner, seeds, "test"),
                                  planner, cfg))
    return c


__all__ = ["Condition", "cached_eval", "evaluate_condition", "merge_counts", "merge_funnels"]
