"""The must-show numbers of the foundation issue, on the fixed held-out test seeds (200 episodes each)."""

import pytest

from robosteer.coords import Subgoal, parse_subgoal
from robosteer.envs.registry import split_seeds
from robosteer.planners import Completion, make_planner
from robosteer.planners.base import Planner
from robosteer.planners.contract import format_output
from robosteer.rollout import rollout

SEEDS = split_seeds("test", 200)


def rate(task, planner):
    res = rollout(task, SEEDS, planner)
    assert all(r.valid for r in res)
    return sum(r.success for r in res) / len(res)


@pytest.mark.parametrize("task", ["ButtonUnmask", "VideoUnmask", "ButtonUnmaskSwap", "VideoUnmaskSwap"])
def test_oracle_memoryless_none(task):
    oracle = rate(task, make_planner("oracle"))
    memoryless = rate(task, make_planner("memoryless"))
    none = rate(task, make_planner("none"))
    assert 0.85 <= oracle <= 0.97
    assert none < memoryless < oracle
    if task.endswith("Swap"):
        assert memoryless <= oracle - 0.3


class ShiftedOracle(Planner):
    """The oracle with every coordinate moved by ``shift`` pixels along x: are coordinates load-bearing?"""

    def __init__(self, shift):
        self.shift, self.oracle = shift, make_planner("oracle")

    def generate(self, requests, sample=False, temperature=1.0):
        out = []
        for r in requests:
            sg = parse_subgoal(r.aux["oracle_subgoal"], "qwen").to_space("pixel")
            moved = Subgoal(sg.verb, sg.obj, sg.a, min(255.0, sg.b + self.shift))
            out.append(Completion(format_output(moved.to_space("qwen").text(), [])))
        return out


def test_actor_follows_the_coordinates():
    exact = rate("ButtonUnmaskSwap", make_planner("oracle"))
    off7 = rate("ButtonUnmaskSwap", ShiftedOracle(7))
    off40 = rate("ButtonUnmaskSwap", ShiftedOracle(40))
    assert off7 < exact - 0.1  # off-centre grasps slip more often
    assert off40 < 0.1  # misses or wrong containers
