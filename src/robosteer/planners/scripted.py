"""Planners that need no learning: the ceiling, the memoryless floor, and no planner at all."""

from __future__ import annotations

from robosteer.coords import format_subgoal
from robosteer.envs.memtable.world import episode_rng
from robosteer.planners.base import Completion, Planner, PlannerRequest, register_planner
from robosteer.planners.contract import format_output


@register_planner("oracle")
class OraclePlanner(Planner):
    """The task's grounded subgoal, and the window frames that carry facts a later decision needs."""

    def generate(self, requests: list[PlannerRequest], sample: bool = False, temperature: float = 1.0,
                 seeds: list[int] | None = None) -> list[Completion]:
        return [Completion(format_output(r.aux["oracle_subgoal"], r.aux["oracle_keyframes"])) for r in requests]


@register_planner("memoryless")
class MemorylessPlanner(Planner):
    """The best a planner can do from the current frame and the instruction alone.

    It knows the stage (the instruction gives the order) and sees every object in the current frame, so it
    grounds the target exactly when the target is the only object that looks like it; among look-alike closed
    containers it must guess, uniformly (seeded by episode and decision, so batches do not change it). Where
    the task says other subgoals look just as right from the frame (count so far unknown: "once more" or
    "press the button now"; which button comes next), it guesses among those too.
    """

    def generate(self, requests: list[PlannerRequest], sample: bool = False, temperature: float = 1.0,
                 seeds: list[int] | None = None) -> list[Completion]:
        out = []
        for r in requests:
            verb, obj = r.aux["stage_verb"], r.aux["stage_object"]
            cands = [(verb, obj, qx, qy) for qx, qy in r.aux["lookalikes_qwen"]] + [
                tuple(a) for a in r.aux.get("alternatives_qwen", ())]
            rng = episode_rng(r.seed * 1009 + r.decision, "memoryless")
            v, o, qx, qy = cands[int(rng.integers(len(cands)))] if len(cands) > 1 else cands[0]
            out.append(Completion(format_output(format_subgoal(v, o, qx, qy))))
        return out


@register_planner("none")
class NoPlanner(Planner):
    """No subgoal: the actor is given only the instruction."""

    grounded = False

    def generate(self, requests: list[PlannerRequest], sample: bool = False, temperature: float = 1.0,
                 seeds: list[int] | None = None) -> list[Completion]:
        return [Completion("") for _ in requests]


__all__ = ["MemorylessPlanner", "NoPlanner", "OraclePlanner"]
