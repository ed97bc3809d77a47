"""Goal frames for goal-conditioned sampling ("Lightweight Adaptation of Pretrained Robot Manipulation
Systems", section 3.2.3).

* ``sim`` -- a scripted expert runs the same initial state in the simulator and its last frame is the goal
  (ground truth, needs the simulator);
* ``generator:MODULE:FUNCTION`` -- a Python callable ``fn(frames uint8 [N, S, S, 3], instructions) -> uint8
  [N, S, S, 3]`` (an image-editing model, say);
* ``command:CMD`` -- a program run once per episode: ``CMD`` with ``{input}``, ``{output}`` and
  ``{instruction}`` replaced (PNG paths and the quoted instruction); it must write the goal image to
  ``{output}``.
* ``none`` -- no goal (plain DDIM without a goal token).

Whatever a generator returns is checked: wrong shape, type or size, a missing or unreadable file, or a failing
command is one clear error naming the source.
"""

from __future__ import annotations

import importlib
import shlex
import subprocess
import tempfile
from pathlib import Path
from typing import Any, Callable

import numpy as np

from robosteer.errors import RobosteerError


def check_source(source: str) -> str:
    if source in ("sim", "none") or source.startswith("generator:") or source.startswith("command:"):
        if source.startswith("generator:") and source.count(":") < 2:
            raise RobosteerError(f"--goal {source!r}: write generator:MODULE:FUNCTION")
        return source
    raise RobosteerError(f"unknown goal source {source!r}: sim, none, generator:MODULE:FUNCTION or command:CMD")


def sim_goals(suite: Any, tasks: list[int], states: list[int], size: int, camera: str | None = None) -> np.ndarray:
    """The scripted expert's last frame of each (task, state) episode, uint8 ``[N, S, S, 3]`` (only that frame
    is rendered)."""
    out = []
    for lo in range(0, len(tasks), suite.batch):
        env = suite.make_env(tasks[lo: lo + suite.batch], states[lo: lo + suite.batch], frame_size=size, camera=camera,
                             lazy_frames=True)
        try:
            expert = suite.expert(env)
            while not env.done.all():
                env.step(expert.act())
            out += list(env.observe(np.arange(env.n)))
        finally:
            env.close()
    return np.stack(out)


def sim_chain_goals(chains: list[Any], size: int) -> np.ndarray:
    """For chains of MemTable-Goal tasks: the scripted expert runs each chain and the frame at the moment each
    task is done is that task's goal, uint8 ``[N, L, S, S, 3]`` (L the longest chain; a task the expert never
    finishes gets the expert's last frame)."""
    from robosteer.envs.memtable.goal import GoalEnv, GoalExpert

    env = GoalEnv([], [], size=size, resample="area", chains=chains)
    expert = GoalExpert(env)
    w = env.world
    L = max(len(c.tasks) for c in chains)
    out = np.zeros((env.n, L, size, size, 3), np.uint8)
    got = np.zeros((env.n, L), bool)
    while not w.done.all():
        env.step(expert.act())
        for i in range(env.n):
            for k, end in enumerate(chains[i].stage_end):
                if not got[i, k] and w.stage[i] >= end:
                    out[i, k], got[i, k] = env.observe([i])[0], True
    last = env.observe(np.arange(env.n))
    for i in range(env.n):
        out[i, ~got[i]] = last[i]
    return out


def _callable(spec: str) -> Callable[..., Any]:
    _, module, name = spec.split(":", 2)
    try:
        fn = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as e:
        raise RobosteerError(f"goal generator {module}:{name} cannot be loaded ({e})") from None
    if not callable(fn):
        raise RobosteerError(f"goal generator {module}:{name} is not callable")
    return fn


def _by_command(cmd: str, frames: np.ndarray, instructions: list[str]) -> np.ndarray:
    from PIL import Image

    out = []
    with tempfile.TemporaryDirectory() as tmp:
        for k, (f, text) in enumerate(zip(frames, instructions)):
            src, dst = Path(tmp) / f"in{k}.png", Path(tmp) / f"out{k}.png"
            Image.fromarray(f).save(src)
            line = cmd.format(input=shlex.quote(str(src)), output=shlex.quote(str(dst)), instruction=shlex.quote(text))
            try:
                proc = subprocess.run(line, shell=True, capture_output=True, text=True, timeout=600)
            except subprocess.TimeoutExpired:
                raise RobosteerError(f"goal command timed out after 600 s: {line}") from None
            if proc.returncode != 0:
                tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or [""]
                raise RobosteerError(f"goal command failed (exit {proc.returncode}): {line}: {tail[0]}")
            if not dst.exists():
                raise RobosteerError(f"goal command wrote no image to {{output}}: {line}")
            try:
                img = Image.open(dst).convert("RGB").resize(f.shape[1::-1], Image.BILINEAR)
            except Exception as e:  # an unreadable file is the generator's fault, said in one line
                raise RobosteerError(f"goal command's output is not an image ({e}): {line}") from None
            out.append(np.asarray(img, np.uint8))
    return np.stack(out)


def generated_goals(source: str, frames: np.ndarray, instructions: list[str]) -> np.ndarray:
    """Goals from an external generator (``generator:`` or ``command:``), checked."""
    if source.startswith("command:"):
        goals = _by_command(source[len("command:"):], frames, instructions)
    else:
        try:
            goals = _callable(source)(frames, list(instructions))
        except RobosteerError:
            raise
        except Exception as e:
            raise RobosteerError(f"goal generator {source[len('generator:'):]} raised {type(e).__name__}: {e}") from None
    if goals is None:
        raise RobosteerError(f"goal generator {source} returned nothing")
    goals = np.asarray(goals)
    if goals.shape != frames.shape:
        raise RobosteerError(f"goal generator {source} returned shape {tuple(goals.shape)}; expected "
                             f"{tuple(frames.shape)} (one uint8 image per frame, the frames' size)")
    if goals.dtype != np.uint8:
        raise RobosteerError(f"goal generator {source} returned {goals.dtype} images; expected uint8")
    return goals


__all__ = ["check_source", "generated_goals", "sim_chain_goals", "sim_goals"]
