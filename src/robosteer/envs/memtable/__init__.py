"""MemTable: the embedded, vectorized numpy tabletop memory benchmark (RoboMME's task families)."""

from robosteer.envs.memtable.env import Frame, MemTableEnv, MemTableVecEnv

__all__ = ["Frame", "MemTableEnv", "MemTableVecEnv"]
