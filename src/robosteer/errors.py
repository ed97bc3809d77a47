"""One exception type for bad user input; the CLI prints its message on one line and exits 2."""

from __future__ import annotations

from typing import Callable


class RobosteerError(Exception):
    """A user-facing error: unknown name, bad value, missing file. The message names the fix."""

    exit_code = 2


def one_line(main: Callable[[], None]) -> None:
    """Run a module's ``main`` (``python -m robosteer.X``): a :class:`RobosteerError` becomes one line on stderr
    and exit code 2, no traceback."""
    import sys

    try:
        main()
    except RobosteerError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(e.exit_code)
