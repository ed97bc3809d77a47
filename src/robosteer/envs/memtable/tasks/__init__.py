from robosteer.envs.memtable.tasks import permanence  # noqa: F401  (registers the tasks)
from robosteer.envs.memtable.tasks.base import (
    DIFFICULTIES,
    SPLITS,
    SUITES,
    TASKS,
    MemTableTask,
    get_task,
    parse_seed_range,
    register_task,
    split_of,
    split_seeds,
)

__all__ = [
    "DIFFICULTIES", "SPLITS", "SUITES", "TASKS", "MemTableTask", "get_task", "parse_seed_range",
    "register_task", "split_of", "split_seeds",
]
