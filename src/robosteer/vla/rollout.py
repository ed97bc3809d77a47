"""Episodes of a token-action policy (or the scripted expert) in a control-level vectorised env.

An env here is anything shaped like :class:`robosteer.envs.memtable.goal.GoalEnv`: ``n``, ``done``,
``success``, ``instructions``, ``observe(idx)`` (frames of the episodes asked for) and ``step(actions[N, D])``.
Every step renders only the running episodes, asks the policy for their actions in one batch and steps all
of them in one call.

Each episode has an integer seed: it seeds the world's chance events and the policy's sampler, so an episode
is the same alone or inside any batch, and a (state, trial) pair is reproducible.
"""

from __future__ import annotations

import time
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
    scene: list[np.ndarray] = field(default_factory=list)  # per row (run_expert, where the env has ``scene``)
    videos: dict[int, list[np.ndarray]] = field(default_factory=dict)  # episode -> frames (``video_of``)


def policy_seed(seed: int) -> int:
    """The sampling seed of an episode's policy: its own stream, apart from the world's chance events."""
    return int(episode_rng(int(seed), "policy").integers(2**62))


def run_policy(env: Any, policy: Any, seeds: list[int], sample: bool = True, temperature: float = 1.0,
               record: bool = False, video_of: tuple[int, ...] = (), progress: Callable[[int], None] | None = None,
               timings: dict[str, float] | None = None) -> Episodes:
    """Run every episode of ``env`` to its end with ``policy`` (a :class:`robosteer.vla.policy.VLAPolicy`).
    ``timings``: seconds spent rendering, encoding, in the policy and in the env are added to it."""
    keys = [policy_seed(s) for s in seeds]
    out = Episodes(np.zeros(env.n, bool), np.zeros(env.n, np.int64))
    d = policy.action_dim
    clock = time.perf_counter
    spent = dict.fromkeys(("render", "encode", "policy", "env"), 0.0)
    while not env.done.all():
        idx = np.nonzero(~env.done)[0]
        t0 = clock()
        frames = env.observe(idx)
        t1 = clock()
        batch = policy.encode(frames, [env.instructions[i] for i in idx])
        t2 = clock()
        acts, toks, lps = policy.act(batch, sample, temperature, [keys[i] for i in idx] if sample else None,
                                     env.t[idx])
        t3 = clock()
        full = np.zeros((env.n, d))
        full[idx] = acts
        env.step(full)
        for k, dt in zip(spent, (t1 - t0, t2 - t1, t3 - t2, clock() - t3)):
            spent[k] += dt
        if record:
            out.frames += list(frames)
            out.row_episode += idx.tolist()
            out.tokens += list(toks)
            out.logps += list(lps)
            out.actions += list(acts)
        for k in np.nonzero(np.isin(idx, video_of))[0] if video_of else ():
            out.videos.setdefault(int(idx[k]), []).append(frames[k])
        if progress is not None:
            progress(len(idx))
    out.success, out.steps = env.success.copy(), env.t.copy()
    if timings is not None:
        for k, v in spent.items():
            timings[k] = timings.get(k, 0.0) + v
    return out


def run_expert(env: Any, expert: Any, record: bool = True) -> Episodes:
    """Run every episode with the scripted expert (``act() -> [N, D]``), recording frames and actions."""
    out = Episodes(np.zeros(env.n, bool), np.zeros(env.n, np.int64))
    while not env.done.all():
        idx = np.nonzero(~env.done)[0]
        frames = env.observe(idx) if record else None
        if record and hasattr(env, "scene"):
            out.scene += list(env.scene(idx))
        acts = expert.act()
        env.step(acts)
        if record:
            out.frames += list(frames)
            out.row_episode += idx.tolist()
            out.actions += list(acts[idx])
    out.success, out.steps = env.success.copy(), env.t.copy()
    return out


def obs_policy(policy: Any, image_key: str = "agentview_image", sample: bool = False, temperature: float = 1.0,
               seed: int = 0) -> Callable[[dict, str], np.ndarray]:
    """``fn(obs, instruction) -> action [D]`` for a one-episode simulator wrapper (LIBERO's and MetaWorld's
    ``evaluate``): the frame ``obs[image_key]`` and the instruction through the same ``encode`` / ``act`` as the
    batched rollouts, so a steering module attached to ``policy`` steers it too."""
    key, step = policy_seed(seed), [0]

    def act(obs: dict, instruction: str) -> np.ndarray:
        batch = policy.encode(np.asarray(obs[image_key])[None], [instruction])
        acts, _tok, _lp = policy.act(batch, sample, temperature, [key] if sample else None, step)
        step[0] += 1
        return acts[0]

    return act


__all__ = ["Episodes", "obs_policy", "policy_seed", "run_expert", "run_policy"]
