"""robosteer <command>: one entry point for tasks, evaluation, videos and benchmarks.

One module per command group (the memory planner's commands, ``sft``, ``metaworld``, ``hf``, ``vla``,
``serve-actor``, ``bench``, ``video``) on the apps and helpers of :mod:`robosteer.cli.common`. Importing them
registers their commands, in the order ``robosteer --help`` lists them."""

from robosteer.cli import planner, sft, metaworld, hf, vla, serve, bench, video  # noqa: F401  (registers commands)
from robosteer.cli.common import app, main

__all__ = ["app", "main"]
