"""The planner interface: a policy over text given images, batched over many requests at once."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from robosteer.registry import Registry


@dataclass
class PlannerRequest:
    """One decision point of one episode.

    ``window``/``keyframes`` are uint8 [256, 256, 3] frames (oldest first) with their subsampled indices.
    ``aux`` carries what only scripted baselines may read: the oracle's subgoal and keyframe positions
    (privileged) and the look-alike candidates of the current frame (what a detector on the current frame
    alone would find). Learned planners must ignore it.
    """

    task: str
    instruction: str
    window: list[Any]  # list[Frame]
    keyframes: list[Any]  # list[Frame]
    seed: int
    decision: int  # index of this planner call within the episode
    aux: dict[str, Any] = field(default_factory=dict)


@dataclass
class Completion:
    text: str
    token_ids: list[int] = field(default_factory=list)
    logprobs: list[float] = field(default_factory=list)


class Planner:
    """Base class. ``grounded`` is False for a planner that gives the actor no subgoal at all."""

    name = "planner"
    grounded = True

    def generate(self, requests: list[PlannerRequest], sample: bool = False, temperature: float = 1.0) -> list[Completion]:
        raise NotImplementedError


PLANNERS: Registry[type[Planner]] = Registry("planner")


def register_planner(name: str):
    def deco(cls: type[Planner]) -> type[Planner]:
        cls.name = name
        return PLANNERS.register(name)(cls)

    return deco


def make_planner(name: str, **kwargs: Any) -> Planner:
    return PLANNERS.get(name)(**kwargs)
