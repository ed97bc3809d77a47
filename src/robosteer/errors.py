"""One exception type for bad user input; the CLI prints its message on one line and exits 2."""


class RobosteerError(Exception):
    """A user-facing error: unknown name, bad value, missing file. The message names the fix."""

    exit_code = 2
