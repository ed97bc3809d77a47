"""Tasks. ``memtable`` is embedded; real simulators (maniskill, metaworld, libero) import lazily."""

import gymnasium as gym


def register_gym_envs() -> None:
    from robosteer.envs.registry import TASKS

    for name in TASKS:
        if "/" in name:  # maniskill/<Task>: ManiSkill's own gym registry serves those
            continue
        env_id = f"robosteer/{name}-v0"
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point="robosteer.envs.memtable.env:MemTableEnv", kwargs={"task": name})
