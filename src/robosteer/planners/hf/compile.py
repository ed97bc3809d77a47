"""``torch.compile`` for repeated blocks, swapped in only while a prefill or a decode capture runs."""

from __future__ import annotations

import contextlib
from typing import Iterator


def _compile_forwards(modules: list, backend: str, dynamic: bool | None) -> list[tuple]:
    """``(module, had its own forward, that forward, its torch.compile'd version)`` for each module."""
    import torch._dynamo

    torch._dynamo.config.cache_size_limit = max(torch._dynamo.config.cache_size_limit, 256)
    return [(m, "forward" in m.__dict__, m.forward, torch.compile(m.forward, backend=backend, dynamic=dynamic))
            for m in modules]


@contextlib.contextmanager
def _swapped_forwards(pairs: list[tuple]) -> Iterator[None]:
    """Within: each module of ``pairs`` (from :func:`_compile_forwards`) runs its compiled forward."""
    for m, _, _, fast in pairs:
        m.forward = fast
    try:
        yield
    finally:
        for m, own, fwd, _ in pairs:
            if own:
                m.forward = fwd
            else:
                del m.forward


__all__ = ["_compile_forwards", "_swapped_forwards"]
