"""Episodes of a token-action policy (or the scripted expert) in a control-level vectorised env.

An env here is anything shaped like :class:`robosteer.envs.memtable.goal.GoalEnv`: ``n``, ``done``,
``success``, ``instructions``, ``observe(idx)`` (frames of the episodes asked for) and ``step(actions[N, D])``.
Every step renders only the running episodes, asks the policy for their actions in one batch and steps all
of them in one call.

Each episode has an integer seed: it seeds the world's chance events and the policy's sampler, so an episode
is the same alone or inside any batch, and a (state, trial) pair is reproducible.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from robosteer.envs.memtable.world import episode_rng


@dataclass
class Episodes:
    """The outcome of ``n`` episodes, and (``record=True``) every policy step: rows ``[R]`` in step order."""

    success: np.ndarray  # [n] bool
    steps: np.ndarray  # [n] control steps taken
    frames: list[np.ndarray] = field(default_factory=list)  # per row: uint8 [H, W, 3] the policy read
    row_episode: list[int] = field(default_factory=list)  # per row: the episode it belongs to
    tokens: list[np.ndarray] = field(default_factory=list)  # per row: [D] action tokens
    logps: list[np.ndarray] = field(default_factory=list)  # per row: [D] their sampling log-probs
    actions: list[np.ndarray] = field(default_factory=list)  # per row: [D] raw actions taken
    videos: dict[int, list[np.ndarray]] = field(default_factory=dict)  # episode -> frames (``video_of``)


def run_policy(env: Any, policy: Any, seeds: list[int], sample: bool = True, temperature: float = 1.0,
               record: bool = False, video_of: tuple[int, ...] = (), progress: Callable[[int], None] | None = None,
               ) -> Episodes:
    """Run every episode of ``env`` to its end with ``policy`` (a :class:`robosteer.vla.policy.VLAPolicy`)."""
    rngs = [episode_rng(int(s), "policy") for s in seeds]
    out = Episodes(np.zeros(env.n, bool), np.zeros(env.n, np.int64))
    d = policy.action_dim
    while not env.done.all():
        idx = np.nonzero(~env.done)[0]
        frames = env.observe(idx)
        batch = policy.encode(frames, [env.instructions[i] for i in idx])
        acts, toks, lps = policy.act(batch, sample, temperature, [rngs[i] for i in idx] if sample else None)
        full = np.zeros((env.n, d))
        full[idx] = acts
        env.step(full)
        if record:
            out.frames += list(frames)
            out.row_episode += idx.tolist()
            out.tokens += list(toks)
            out.logps += list(lps)
            out.actions += list(acts)
        for k, i in enumerate(idx.tolist()):
            if i in video_of:
                out.videos.setdefault(i, []).append(frames[k])
        if progress is not None:
            progress(len(idx))
    out.success, out.steps = env.success.copy(), env.t.copy()
    return out


def run_expert(env: Any, expert: Any, record: bool = True) -> Episodes:
    """Run every episode with the scripted expert (``act() -> [N, D]``), recording frames and actions."""
    out = Episodes(np.zeros(env.n, bool), np.zeros(env.n, np.int64))
    while not env.done.all():
        idx = np.nonzero(~env.done)[0]
        frames = env.observe(idx) if record else None
        acts = expert.act()
        env.step(acts)
        if record:
            out.frames += list(frames)
            out.row_episode += idx.tolist()
            out.actions += list(acts[idx])
    out.success, out.steps = env.success.copy(), env.t.copy()
    return out


__all__ = ["Episodes", "run_expert", "run_policy"]
