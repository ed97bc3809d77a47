"""Name-keyed registries (tasks, planners, ...) with 'did you mean' errors instead of if/elif chains."""

from __future__ import annotations

import difflib
from typing import Callable, Generic, Iterator, TypeVar

from robosteer.errors import RobosteerError

T = TypeVar("T")


def did_you_mean(name: str, choices: list[str]) -> str:
    close = difflib.get_close_matches(name, choices, n=1, cutoff=0.5)
    if not close:
        close = [c for c in choices if c.lower() == name.lower()]
    return f"; did you mean {close[0]!r}?" if close else f"; choose from {', '.join(sorted(choices))}"


class Registry(Generic[T]):
    """Names to objects. ``loader`` (optional) imports the modules that register the built-in entries; it runs
    once, on the first lookup, so importing the registry itself stays cheap."""

    def __init__(self, kind: str, loader: Callable[[], None] | None = None):
        self.kind = kind
        self._items: dict[str, T] = {}
        self._loader = loader

    def load_with(self, loader: Callable[[], None]) -> None:
        """Install the loader that imports the built-in entries (run once, on the first lookup)."""
        self._loader = loader

    def _load(self) -> None:
        if self._loader is not None:
            loader, self._loader = self._loader, None  # entries registered while loading do not recurse
            loader()

    def register(self, name: str) -> Callable[[T], T]:
        def deco(obj: T) -> T:
            if name in self._items:
                raise ValueError(f"{self.kind} {name!r} registered twice")
            self._items[name] = obj
            return obj

        return deco

    def get(self, name: str) -> T:
        self._load()
        try:
            return self._items[name]
        except KeyError:
            raise RobosteerError(f"unknown {self.kind} {name!r}{did_you_mean(name, list(self._items))}") from None

    def names(self) -> list[str]:
        self._load()
        return list(self._items)

    def __contains__(self, name: str) -> bool:
        self._load()
        return name in self._items

    def __iter__(self) -> Iterator[str]:
        self._load()
        return iter(self._items)
