"""The pre-RL quality gate ("Memory-Augmented VLM Planners for Long-Horizon VLA Control via RL", table 7): planner vs oracle ceiling vs a shifted-coordinate control.

The control perturbs every coordinate the planner emits by ``shift`` pixels (a seeded random direction per
episode and decision) before the actor sees it. If the actor ignored coordinates, the control would match the
planner; a planner clearly above its control has load-bearing coordinates.
"""

from __future__ import annotations

import math
from typing import Any

from robosteer.coords import Subgoal
from robosteer.envs.memtable.world import episode_rng
from robosteer.eval.evaluator import EvalSpec, evaluate
from robosteer.planners.base import Completion, Planner, PlannerRequest
from robosteer.planners.contract import format_output, parse_output
from robosteer.planners.scripted import OraclePlanner
from robosteer.rollout import RolloutConfig


class ShiftedPlanner(Planner):
    """Wraps a planner; moves each valid emitted coordinate ``shift_px`` pixels before the actor."""

    def __init__(self, inner: Planner, shift_px: float):
        self.inner, self.shift_px = inner, float(shift_px)
        self.name = f"{inner.name}+shift{shift_px:g}px"

    def generate(self, requests: list[PlannerRequest], sample: bool = False, temperature: float = 1.0,
                 seeds: list[int] | None = None) -> list[Completion]:
        outs = self.inner.generate(requests, sample=sample, temperature=temperature, seeds=seeds)
        moved = []
        for r, c in zip(requests, outs):
            p = parse_output(c.text, len(r.window))
            if not p.valid:
                moved.append(c)
                continue
            y, x = p.subgoal.pixel_yx
            ang = episode_rng(r.seed * 7919 + r.decision, "shift").random() * 2 * math.pi
            y = min(max(y + self.shift_px * math.sin(ang), 0.0), 256.0)
            x = min(max(x + self.shift_px * math.cos(ang), 0.0), 256.0)
            sg = Subgoal(p.subgoal.verb, p.subgoal.obj, y, x, "pixel").to_space("qwen")
            moved.append(Completion(format_output(sg.text(), p.positions), c.token_ids, c.logprobs))
        return moved


def probe(task: str, planner: Planner, seeds: list[int], shift_px: float, split: str = "test",
          difficulty: str | None = None, cfg: RolloutConfig | None = None, planner_name: str = "planner") -> dict[str, Any]:
    cfg = cfg or RolloutConfig()
    runs = {
        "oracle": evaluate(EvalSpec(task, "oracle", seeds, split, difficulty), OraclePlanner(), cfg),
        planner_name: evaluate(EvalSpec(task, planner_name, seeds, split, difficulty), planner, cfg),
        f"shifted {shift_px:g}px": evaluate(EvalSpec(task, f"shifted {shift_px:g}px", seeds, split, difficulty),
                                            ShiftedPlanner(planner, shift_px), cfg),
    }
    ceiling = runs["oracle"]["mean_progress"] or 1e-9
    table = []
    for name, r in runs.items():
        table.append({"policy": name, "episodes": r["episodes"], "valid_episodes": r["valid_episodes"],
                      "success_rate": r["success_rate"], "success_ci95": r["success_ci95"],
                      "success_rate_all": r["success_rate_all"], "mean_progress": r["mean_progress"],
                      "pct_of_ceiling": 100.0 * r["mean_progress"] / ceiling})
    p_eps = {e["seed"]: e["progress"] for e in runs[planner_name]["per_episode"]}
    s_eps = {e["seed"]: e["progress"] for e in runs[f"shifted {shift_px:g}px"]["per_episode"]}
    wins = sum(p_eps[s] > s_eps[s] for s in p_eps)
    losses = sum(p_eps[s] < s_eps[s] for s in p_eps)
    return {"task": task, "seeds": runs["oracle"]["seeds"], "shift_px": shift_px, "table": table,
            "head_to_head": {"planner_wins": wins, "shifted_wins": losses, "decided": wins + losses,
                             "ties": len(p_eps) - wins - losses},
            "progress_gain_over_shifted": runs[planner_name]["mean_progress"]
            - runs[f"shifted {shift_px:g}px"]["mean_progress"]}
