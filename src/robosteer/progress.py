"""Progress of long loops, one mechanism for every lever: a rich bar on a terminal, and off one (a log file, a
pipe, CI) nothing per step and one summary line when the stage ends.

    with Bar(len(episodes), "vla eval", "ep") as bar:
        for chunk in chunks:
            ...
            bar.update(len(chunk))
            bar.set_postfix(loss=f"{loss:.3f}")

Under torchrun only rank 0 shows it. The bar goes to stderr; the summary line to stdout, with the other lines a
command prints (``vla eval: 40/40 ep in 12.3s``).
"""

from __future__ import annotations

import os
import sys
import time
from typing import Any


def _rank() -> int:
    return int(os.environ.get("RANK", "0") or 0)


class Bar:
    """``total`` units of work called ``desc``; ``update(n)`` as they finish; ``close()`` (or the end of a
    ``with`` block) ends the stage. ``terminal`` overrides the check of stderr (tests)."""

    def __init__(self, total: int, desc: str, unit: str = "it", terminal: bool | None = None):
        self.total, self.desc, self.unit = int(total), desc, unit
        self.done = 0
        self.postfix = ""
        self.t0 = time.perf_counter()
        self.on = _rank() == 0
        self.live = self.on and (sys.stderr.isatty() if terminal is None else terminal)
        self._progress = self._task = None
        self._closed = False
        if self.live:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            self._progress = Progress(TextColumn(desc), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                                      TextColumn("{task.fields[info]}"), console=Console(stderr=True),
                                      transient=True)
            self._progress.start()
            self._task = self._progress.add_task(desc, total=self.total, info="")

    def update(self, n: int = 1) -> None:
        self.done += int(n)
        if self._progress is not None:
            self._progress.update(self._task, completed=self.done, info=self.postfix)

    def set_postfix(self, **fields: Any) -> None:
        """Fields shown beside the bar and in the summary line (``loss=0.123`` shows ``loss 0.123``)."""
        self.describe(" ".join(f"{k} {v}" for k, v in fields.items()))

    def describe(self, text: str) -> None:
        """The text beside the bar and in the summary line."""
        self.postfix = text
        if self._progress is not None:
            self._progress.update(self._task, info=text)

    def summary(self) -> str:
        tail = f"; {self.postfix}" if self.postfix else ""
        return f"{self.desc}: {self.done}/{self.total} {self.unit} in {time.perf_counter() - self.t0:.1f}s{tail}"

    def close(self, ok: bool = True) -> None:
        """End the stage: the bar goes away and, off a terminal, one summary line (only when it finished)."""
        if self._closed:
            return
        self._closed = True
        if self._progress is not None:
            self._progress.stop()
        if self.on and ok and not self.live:
            print(self.summary(), flush=True)

    def __enter__(self) -> "Bar":
        return self

    def __exit__(self, kind: Any, *_: Any) -> None:
        self.close(ok=kind is None)


__all__ = ["Bar"]
