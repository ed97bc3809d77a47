"""Tasks. ``memtable`` is embedded; real simulators (maniskill, metaworld, libero) import lazily."""

import gymnasium as gym

from robosteer.envs.registry import TASKS


def _load_builtin_tasks() -> None:
    from robosteer.envs.maniskill import tasks as _maniskill  # noqa: F401  (maniskill/<Task>; no simulator import)
    from robosteer.envs.memtable.tasks import counting, imitation, permanence, referential  # noqa: F401
    from robosteer.envs.registry import load_entry_points

    load_entry_points()  # installed packages' task adapters (by name; imported when first named)


TASKS.load_with(_load_builtin_tasks)


def register_gym_envs() -> None:
    from robosteer.envs.registry import get_task

    for name in TASKS:
        if get_task(name).simulator != "memtable":  # ManiSkill tasks: ManiSkill's own gym registry serves those
            continue
        env_id = f"robosteer/{name}-v0"
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point="robosteer.envs.memtable.env:MemTableEnv", kwargs={"task": name})
