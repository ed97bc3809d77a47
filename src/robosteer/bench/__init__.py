"""Benchmark programs that ship with the package (``robosteer bench env``); the others live in ``benchmarks/``."""
