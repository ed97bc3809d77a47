"""MemTable: the embedded, vectorized numpy tabletop memory benchmark (RoboMME's task families)."""

from robosteer.envs.memtable.env import Frame, MemTableEnv, MemTableVecEnv
from robosteer.envs.memtable.tasks import TASKS, get_task

__all__ = ["Frame", "MemTableEnv", "MemTableVecEnv", "TASKS", "get_task"]
