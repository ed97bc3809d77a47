"""ManiSkill3 versions of MemTable tasks: the same seeded episode specs (layout, colours, stages, events,
instructions, held-out seeds), realized in real physics by two task adapters, run by
:class:`~robosteer.envs.maniskill.vec_env.AdapterVecEnv`: the Permanence scene
(:class:`~robosteer.envs.maniskill.permanence.PermanenceAdapter`) and the tabletop scene of cubes, pads, a bin
and buttons (:class:`~robosteer.envs.maniskill.tabletop.TabletopAdapter`: one counting, one referential and one
imitation task).

Registered as ``maniskill/<Task>``; they are not members of the MemTable suites (``suite:all`` stays the 16
embedded tasks). Importing this module does not import ManiSkill.
"""

from __future__ import annotations

from robosteer.envs.maniskill.permanence import PermanenceAdapter
from robosteer.envs.maniskill.tabletop import TabletopAdapter
from robosteer.envs.registry import TASKS
from robosteer.envs.memtable.tasks.counting import PickXtimes
from robosteer.envs.memtable.tasks.imitation import PatternLock
from robosteer.envs.memtable.tasks.permanence import ButtonUnmask, ButtonUnmaskSwap, VideoUnmask, VideoUnmaskSwap
from robosteer.envs.memtable.tasks.referential import PickHighlight

PREFIX = "maniskill/"
SUPPORTED = {"ButtonUnmask": (ButtonUnmask, PermanenceAdapter), "VideoUnmask": (VideoUnmask, PermanenceAdapter),
             "ButtonUnmaskSwap": (ButtonUnmaskSwap, PermanenceAdapter),
             "VideoUnmaskSwap": (VideoUnmaskSwap, PermanenceAdapter), "PickXtimes": (PickXtimes, TabletopAdapter),
             "PickHighlight": (PickHighlight, TabletopAdapter), "PatternLock": (PatternLock, TabletopAdapter)}


def _register() -> None:
    for name, (base, adapter) in SUPPORTED.items():
        full = PREFIX + name
        if full in TASKS:
            continue
        cls = type(f"ManiSkill{name}", (base, adapter), {"simulator": "maniskill", "difficulties": ("medium",),
                                                 "__doc__": f"{name} on ManiSkill3 (medium difficulty)."})
        cls.name, cls.suite = full, base.suite
        TASKS.register(full)(cls)


_register()
