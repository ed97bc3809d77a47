"""The task registry (MemTable's embedded tasks and their ManiSkill3 versions), suites and the fixed seed splits.

Tasks register with ``@register_task(name, suite)``. The built-in task modules are imported on the first lookup,
by the loader the ``robosteer.envs`` package installs (so this module imports no task module itself).
"""

from __future__ import annotations

import re
from typing import Any

from robosteer.envs.task import DIFFICULTIES
from robosteer.errors import RobosteerError
from robosteer.registry import Registry, did_you_mean


TASKS: Registry[type] = Registry("task")
SUITES = ("counting", "permanence", "referential", "imitation")

# Disjoint, fixed seed ranges [lo, hi); held-out test seeds start at 20260601.
SPLITS: dict[str, tuple[int, int]] = {
    "train": (0, 10_000_000),
    "val": (10_000_000, 10_100_000),
    "test": (20_260_601, 20_360_601),
}


def register_task(name: str, suite: str):
    if suite not in SUITES:
        raise ValueError(f"suite {suite!r} not in {SUITES}")

    def deco(cls: type) -> type:
        cls.name, cls.suite = name, suite
        return TASKS.register(name)(cls)

    return deco


ENTRY_POINTS = "robosteer.tasks"  # packaging entry-point group: task name -> "module:AdapterClass"
_ENTRY: dict[str, str] = {}  # installed packages' adapters by name, imported when first named


def get_task(name: str) -> Any:
    """The task registered as ``name``; ``module:Class`` imports a user's ManiSkill3 task adapter (a
    :class:`robosteer.envs.maniskill.adapter.TaskAdapter` subclass) and registers it under that name, as
    gymnasium's entry points do; a name an installed package declares (:func:`entry_point_tasks`) imports its
    adapter the same way."""
    if name not in TASKS:
        if name in _ENTRY:
            register_adapter(_ENTRY[name], name)
        elif ":" in name and not name.startswith("suite:"):
            register_adapter(name)
    return TASKS.get(name)()


def register_adapter(ref: str, name: str | None = None) -> type:
    """Import ``module:Class`` and register the adapter class as task ``name`` (default: ``ref``)."""
    import importlib

    from robosteer.envs.maniskill.adapter import TaskAdapter

    name = name or ref
    module, _, attr = ref.partition(":")
    if not module or not attr:
        raise RobosteerError(f"bad task {ref!r}: expected module:AdapterClass (e.g. mypkg.tasks:StackTwice)")
    try:
        mod = importlib.import_module(module)
    except Exception as e:  # ImportError, or an error the module raises while importing
        raise RobosteerError(f"task {ref!r}: cannot import module {module!r} ({type(e).__name__}: {e}); put it "
                             "on PYTHONPATH or install its package") from None
    cls = getattr(mod, attr, None)
    if cls is None:
        have = sorted(k for k, v in vars(mod).items() if isinstance(v, type) and issubclass(v, TaskAdapter)
                      and v is not TaskAdapter)
        raise RobosteerError(f"task {ref!r}: module {module!r} has no {attr!r}"
                             + (f" (its task adapters: {', '.join(have)})" if have else ""))
    if not (isinstance(cls, type) and issubclass(cls, TaskAdapter)):
        raise RobosteerError(f"task {ref!r} is not a task adapter: subclass "
                             "robosteer.envs.maniskill.adapter.TaskAdapter")
    if name not in TASKS:
        sub = type(cls.__name__, (cls,), {"name": name, "suite": cls.suite or "user", "__doc__": cls.__doc__,
                                          "__module__": cls.__module__})
        TASKS.register(name)(sub)
    return cls


def load_entry_points() -> None:
    """Note the adapters installed packages declare (``[project.entry-points."robosteer.tasks"]``:
    ``TaskName = "module:AdapterClass"``) without importing them: :func:`get_task` imports one when it is
    named, so importing robosteer never imports a user's simulator code."""
    from importlib.metadata import entry_points

    for ep in entry_points(group=ENTRY_POINTS):
        _ENTRY.setdefault(ep.name, ep.value)


def entry_point_tasks() -> list[str]:
    """The task names installed packages declare (not yet imported)."""
    TASKS.names()  # the loader notes them
    return list(_ENTRY)


def resolve_tasks(name: str) -> list[str]:
    """``suite:all`` / ``suite:<suite>`` -> that suite's task names (suite order, then registration order);
    ``A,B`` -> those tasks; a task name -> ``[name]``. Unknown names get one clear error."""
    if "," in name:
        out = [t for part in name.split(",") if part.strip() for t in resolve_tasks(part.strip())]
        return list(dict.fromkeys(out))
    if not name.startswith("suite:"):
        get_task(name)
        return [name]
    suite = name[len("suite:"):]
    if suite != "all" and suite not in SUITES:
        raise RobosteerError(f"unknown suite {suite!r}{did_you_mean(suite, ['all', *SUITES])}")
    names = TASKS.names()
    return [n for s in SUITES for n in names
            if get_task(n).suite == s and suite in ("all", s) and get_task(n).simulator == "memtable"]


def split_of(seed: int) -> str:
    for name, (lo, hi) in SPLITS.items():
        if lo <= seed < hi:
            return name
    return "none"


def split_seeds(split: str, n: int) -> list[int]:
    if split not in SPLITS:
        raise RobosteerError(f"unknown split {split!r}{did_you_mean(split, list(SPLITS))}")
    lo, hi = SPLITS[split]
    if n < 1 or n > hi - lo:
        raise RobosteerError(f"--episodes must be in 1..{hi - lo} for split {split!r}, got {n}")
    return list(range(lo, lo + n))


def parse_seed_range(text: str) -> list[int]:
    """``"A-B"`` (inclusive) or ``"A"`` -> seeds; one clear error otherwise."""
    m = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", text or "")
    if m is None:
        raise RobosteerError(f"bad seed range {text!r}: expected A-B with 0 <= A <= B, e.g. 20260601-20260800")
    a = int(m[1])
    b = int(m[2]) if m[2] is not None else a
    if b < a:
        raise RobosteerError(f"bad seed range {text!r}: end {b} is below start {a}")
    if b - a + 1 > 1_000_000:
        raise RobosteerError(f"seed range {text!r} has {b - a + 1} seeds; at most 1,000,000")
    return list(range(a, b + 1))




__all__ = ["DIFFICULTIES", "ENTRY_POINTS", "SPLITS", "SUITES", "TASKS", "entry_point_tasks", "get_task",
           "load_entry_points",
           "parse_seed_range", "register_adapter", "register_task", "resolve_tasks", "split_of", "split_seeds"]
