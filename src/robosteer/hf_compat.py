"""What changed in transformers' KV-cache API within the 5.x versions robosteer supports (>=5.17, <6): the name a
model's ``forward`` gives its cache argument (``past_key_values`` in 5.17, ``cache`` later) and the attribute of
the output that carries it back."""

from __future__ import annotations

import functools
import inspect
from typing import Any, Callable


def cache_kwarg(forward: Callable[..., Any]) -> str:
    """``"cache"`` where ``forward`` takes an argument of that name, else ``"past_key_values"`` (read once per
    function: a forward pass asks on every call)."""
    return _cache_kwarg(getattr(forward, "__func__", forward))


@functools.lru_cache(maxsize=None)
def _cache_kwarg(fn: Callable[..., Any]) -> str:
    return "cache" if "cache" in inspect.signature(fn).parameters else "past_key_values"


def output_cache(out: Any) -> Any:
    """The KV cache a forward pass returned (``out.cache`` or ``out.past_key_values``)."""
    cache = getattr(out, "cache", None)
    return cache if cache is not None else getattr(out, "past_key_values", None)


__all__ = ["cache_kwarg", "output_cache"]
