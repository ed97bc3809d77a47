"""A streaming episode as a generator ("Memory-Augmented VLM Planners for Long-Horizon VLA Control via RL", section 3.2).

The generator yields a :class:`PlannerRequest` at each planner-driven decision point and receives the
:class:`Completion` through ``send()``; it yields a :class:`SubgoalCommand` whenever the actor must execute a
subgoal and receives the new frames. It returns the finished :class:`EpisodeResult`. The driver answers all
pending requests of many episodes with one batched planner call and all pending commands with one batched
environment step.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Generator

from robosteer.coords import Subgoal, to_qwen_xy
from robosteer.memory.window import MemoryState
from robosteer.planners.base import Completion, PlannerRequest
from robosteer.planners.contract import parse_output

DEFAULT_ORACLE_STAGES = frozenset({"press", "place"})  # the paper's evaluator: the oracle presses and puts down


@dataclass
class SubgoalCommand:
    subgoal: Subgoal | None  # pixel space; None: act on the instruction alone


@dataclass
class CallRecord:
    """One decision point: who drove it, what was shown, what came back."""

    t: int
    stage: int
    driver: str  # "planner" or "oracle"
    subgoal: str  # actor-facing text ("" for none)
    window: list[int]
    keyframes: list[int]
    output: str = ""
    valid: bool = True
    kind: str = "valid"
    nominated: list[int] = field(default_factory=list)


@dataclass
class EpisodeResult:
    task: str
    seed: int
    success: bool
    progress: float
    status: str
    reason: str
    steps: int
    valid: bool  # every planner output was well-formed
    invalid_kinds: Counter
    calls: list[CallRecord]
    frames: dict[int, Any] | None = None  # index -> Frame, only when kept (videos)
    video: list[Any] | None = None  # every recorded control step's Frame, only when kept


def run_episode(
    env: Any,
    i: int,
    memory: MemoryState,
    grounded: bool = True,
    oracle_stages: frozenset[str] = DEFAULT_ORACLE_STAGES,
    keep_frames: bool = False,
    max_decisions: int | None = None,
    retry_invalid: bool = True,
) -> Generator[PlannerRequest | SubgoalCommand, Any, EpisodeResult]:
    """Episode ``i`` of a :class:`~robosteer.envs.memtable.MemTableVecEnv` that has been reset.

    An invalid output executes nothing and the planner is asked again (a sampled planner may do better), up
    to the decision budget. ``retry_invalid=False`` (greedy decoding: the same input gives the same output)
    ends the episode at the first invalid output instead, status ``invalid``.
    """
    frames = {f.index: f for f in env.frames[i]}
    for f in env.frames[i]:
        memory.observe(f.index)
    calls: list[CallRecord] = []
    invalid: Counter = Counter()
    info0 = env.info(i)
    budget = max_decisions or info0["max_decisions"] or 3 * info0["n_stages"] + 2
    decision = 0
    while not env.done(i) and len(calls) < budget:
        info = env.info(i)
        oracle = env.oracle_subgoal(i)
        kf, win = memory.view()
        if info["stage_verb"] in oracle_stages:
            rec = CallRecord(info["steps"], info["stage"], "oracle", oracle.text(), win, kf)
            sg: Subgoal | None = oracle
        else:
            window_frames = [frames[k] for k in win]
            req = PlannerRequest(
                task=env.task.name,
                instruction=env.instruction(i),
                window=window_frames,
                keyframes=[frames[k] for k in kf],
                seed=env.world.specs[i].seed,
                decision=decision,
                aux={**_aux(env, i, oracle, window_frames), "stage": int(info["stage"])},
            )
            completion: Completion = yield req
            decision += 1
            rec = CallRecord(info["steps"], info["stage"], "planner", "", win, kf, output=completion.text)
            if grounded:
                parsed = parse_output(completion.text, len(win))
                rec.valid, rec.kind = parsed.valid, parsed.kind
                if parsed.valid:
                    rec.nominated = memory.nominate(list(parsed.positions), win)
                    sg = parsed.subgoal.to_space("pixel")
                    rec.subgoal = sg.text()
                else:
                    invalid[parsed.kind] += 1
                    sg = None
            else:
                sg = None
            if grounded and not rec.valid:
                calls.append(rec)
                if not retry_invalid:
                    break
                continue  # nothing to execute; the next call may do better (sampling) or use up the budget
        calls.append(rec)
        new = yield SubgoalCommand(sg)
        for f in new:
            frames[f.index] = f
            memory.observe(f.index)
    info = env.info(i)
    status = info["status"] if env.done(i) else ("invalid" if invalid and not retry_invalid else "stalled")
    return EpisodeResult(
        task=env.task.name,
        seed=env.world.specs[i].seed,
        success=info["success"],
        progress=info["progress"],
        status=status,
        reason=info["reason"] or status,
        steps=info["steps"],
        valid=not invalid,
        invalid_kinds=invalid,
        calls=calls,
        frames=frames if keep_frames else None,
        video=(list(env.video_frames[i]) if env.record_every else sorted(frames.values(), key=lambda f: f.t))
        if keep_frames
        else None,
    )


def _aux(env: Any, i: int, oracle: Subgoal, window: list[Any]) -> dict[str, Any]:
    q = oracle.to_space("qwen")
    looks = env.lookalikes(i)
    return {
        "oracle_subgoal": q.text(),
        "oracle_keyframes": [p + 1 for p, f in enumerate(window) if f.key],
        "stage_verb": oracle.verb,
        "stage_object": oracle.obj,
        "lookalikes": looks,  # pixel (y, x)
        "lookalikes_qwen": [to_qwen_xy(min(max(y, 0), 256), min(max(x, 0), 256)) for y, x in looks],  # (x, y)
        # other subgoals the current frame cannot tell from the right one: (verb, object, qwen x, qwen y)
        "alternatives_qwen": [(v, o, *to_qwen_xy(min(max(y, 0), 256), min(max(x, 0), 256)))
                              for v, o, y, x in env.world.alternatives(i)],
    }


