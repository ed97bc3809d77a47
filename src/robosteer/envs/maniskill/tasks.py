"""ManiSkill3 versions of MemTable tasks: the same seeded episode specs (layout, colours, stages, events,
instructions, held-out seeds), realized in real physics by the Permanence adapter
(:class:`~robosteer.envs.maniskill.permanence.PermanenceAdapter`, run by
:class:`~robosteer.envs.maniskill.vec_env.AdapterVecEnv`).

Registered as ``maniskill/<Task>``; they are not members of the MemTable suites (``suite:all`` stays the 16
embedded tasks). Importing this module does not import ManiSkill.
"""

from __future__ import annotations

from robosteer.envs.maniskill.permanence import PermanenceAdapter
from robosteer.envs.registry import TASKS
from robosteer.envs.memtable.tasks.permanence import ButtonUnmask, ButtonUnmaskSwap, VideoUnmask, VideoUnmaskSwap

PREFIX = "maniskill/"
SUPPORTED = {"ButtonUnmask": ButtonUnmask, "VideoUnmask": VideoUnmask, "ButtonUnmaskSwap": ButtonUnmaskSwap,
             "VideoUnmaskSwap": VideoUnmaskSwap}


def _register() -> None:
    for name, base in SUPPORTED.items():
        full = PREFIX + name
        if full in TASKS:
            continue
        cls = type(f"ManiSkill{name}", (base, PermanenceAdapter), {"simulator": "maniskill", "difficulties": ("medium",),
                                                 "__doc__": f"{name} on ManiSkill3 (medium difficulty)."})
        cls.name, cls.suite = full, base.suite
        TASKS.register(full)(cls)


_register()
