"""MemTable's sixteen tasks in RoboMME's four suites; importing a module registers its tasks."""

from robosteer.envs.memtable.tasks import counting, imitation, permanence, referential  # noqa: F401  (registers)
from robosteer.envs.memtable.tasks.base import MemTableTask, spaced_points

__all__ = ["MemTableTask", "counting", "imitation", "permanence", "referential", "spaced_points"]
