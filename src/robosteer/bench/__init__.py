"""Benchmark code that ships with the package: ``robosteer bench env`` (:mod:`.env`), and the workloads and timing
helpers the hf benchmarks in ``benchmarks/`` and their tests share (:mod:`.hf_workload`), one timed VLA GRPO
step (:mod:`.vla`)."""
