from robosteer.envs.memtable.tasks import counting, imitation, permanence, referential  # noqa: F401  (registers)
from robosteer.envs.maniskill import tasks as _maniskill_tasks  # noqa: F401,E402  (maniskill/<Task>, lazy sim)
from robosteer.envs.memtable.tasks.base import (
    DIFFICULTIES,
    SPLITS,
    SUITES,
    TASKS,
    MemTableTask,
    get_task,
    parse_seed_range,
    register_task,
    resolve_tasks,
    split_of,
    split_seeds,
)

__all__ = [
    "DIFFICULTIES", "SPLITS", "SUITES", "TASKS", "MemTableTask", "get_task", "parse_seed_range",
    "register_task", "resolve_tasks", "split_of", "split_seeds",
]
