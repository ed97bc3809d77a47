"""Expert videos for the video planner, and the clips it trains on.

Videos come from a goal suite's scripted expert on *training* states only (:mod:`robosteer.envs.suites`:
MemTable-Goal's states from 1000 on; MetaWorld's seeds from 50 on, on each of the three cameras), successful
episodes only, every control step's frame including the last. Clips are sampled as AVDC samples its MetaWorld
data: a random start frame, then ``frames + 1`` frames evenly spaced from it to the episode's last frame, the
first being the condition and the last the goal.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from robosteer.envs.suites import Suite
from robosteer.errors import RobosteerError


@dataclass
class Videos:
    frames: np.ndarray  # uint8 [R, S, S, 3]: every episode's frames, one after another
    start: np.ndarray  # [E] first row of each episode
    length: np.ndarray  # [E] frames of each episode (its steps + 1)
    task: np.ndarray  # [E] task id within the suite
    camera: np.ndarray  # [E] camera index (MetaWorld; 0 on MemTable)
    state: np.ndarray  # [E] initial state

    @property
    def episodes(self) -> int:
        return int(len(self.start))

    def save(self, path: str | Path) -> None:
        tmp = Path(str(path) + ".tmp.npz")
        np.savez(tmp, frames=self.frames, start=self.start, length=self.length, task=self.task,
                 camera=self.camera, state=self.state)
        tmp.replace(path)

    @classmethod
    def load(cls, path: str | Path) -> "Videos":
        with np.load(path) as z:
            return cls(*(z[k] for k in ("frames", "start", "length", "task", "camera", "state")))

    def episode(self, e: int) -> np.ndarray:
        return self.frames[self.start[e]: self.start[e] + self.length[e]]

    def clip_rows(self, episodes: np.ndarray, rng: np.random.Generator, frames: int) -> np.ndarray:
        """``[B, frames + 1]`` frame rows: for each episode a random start, then evenly spaced to its end."""
        out = np.empty((len(episodes), frames + 1), np.int64)
        for i, e in enumerate(episodes):
            n = int(self.length[e])
            s = int(rng.integers(0, n))
            out[i] = self.start[e] + s + np.linspace(0, n - 1 - s, frames + 1).astype(np.int64)
        return out


def collect_videos(suite: Suite, tasks: list[int], episodes_per_task: int, size: int,
                   cameras: tuple[str, ...] = ("corner",), start: int | None = None, progress: bool = False) -> Videos:
    """Expert episodes ``start, start + 1, ...`` (default: the suite's first training state) of each task on
    each camera, frames at ``size`` px; failed episodes are dropped."""
    start = suite.train_start if start is None else start
    if start < suite.n_eval_states:
        raise RobosteerError(f"video data must come from training states ({suite.train_start} on), not {start}")
    cams = cameras if suite.name == "metaworld" else ("",)
    frames, starts, lengths, task_ids, cam_ids, states = [], [], [], [], [], []
    row = 0
    bar = None
    if progress:
        from robosteer.progress import Bar

        bar = Bar(len(tasks) * len(cams) * episodes_per_task, "expert videos", "ep")
    for ci, cam in enumerate(cams):
        for t in tasks:
            todo = list(range(start, start + episodes_per_task))
            for lo in range(0, len(todo), suite.batch):
                chunk = todo[lo: lo + suite.batch]
                env = suite.make_env([t] * len(chunk), chunk, frame_size=size, camera=cam or None)
                try:
                    eps = record_episodes(env, suite.expert(env))
                finally:
                    env.close()
                for k, (ok, fr) in enumerate(eps):
                    if ok:
                        frames.append(fr)
                        starts.append(row)
                        lengths.append(len(fr))
                        task_ids.append(t)
                        cam_ids.append(ci)
                        states.append(chunk[k])
                        row += len(fr)
                if bar is not None:
                    bar.update(len(chunk))
            suite.release()  # this (task, camera) does not come again
    if bar is not None:
        bar.close()
    if not frames:
        raise RobosteerError("the expert succeeded on no episode: no videos to train on")
    return Videos(np.concatenate(frames), np.array(starts), np.array(lengths), np.array(task_ids), np.array(cam_ids),
                  np.array(states))


def record_episodes(env: Any, expert: Any) -> list[tuple[bool, np.ndarray]]:
    """Run every episode of ``env`` with ``expert``; per episode (success, uint8 frames [T + 1, S, S, 3])."""
    n = env.n
    seq: list[list[np.ndarray]] = [[] for _ in range(n)]
    while True:
        idx = np.nonzero(~env.done)[0]
        if len(idx) == 0:
            break
        for i, f in zip(idx, env.observe(idx)):
            seq[int(i)].append(f)
        env.step(expert.act())
    last = env.observe(np.arange(n))
    ok = env.success
    return [(bool(ok[i]), np.stack(seq[i] + [last[i]])) for i in range(n)]


__all__ = ["Videos", "collect_videos", "record_episodes"]
