"""How a study runs its stages: a resumable timing ledger and condition jobs in worker processes."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any, Callable


class StageLedger:
    """Wall time per stage: this invocation's (``times``) and, with a ``ledger`` file, the sum over every
    invocation that worked on the study (``total``, ``wall_total``, ``invocations``), so a resumed study still
    reports what its stages cost. The ledger is rewritten after each stage; a run killed mid-stage adds nothing
    for that stage."""

    def __init__(self, log: Callable[[str], None], ledger: Path | None = None, tag: str = "demo"):
        self.times: dict[str, float] = {}
        self.log = log
        self.tag = tag
        self.ledger = ledger
        self.total: dict[str, float] = {}
        self.wall_before, self.invocations = 0.0, 1
        self.t0 = time.perf_counter()
        if ledger is not None and ledger.exists():
            try:
                d = json.loads(ledger.read_text())
                self.total = {str(k): float(v) for k, v in d["stage_seconds"].items()}
                self.wall_before, self.invocations = float(d["wall_s"]), int(d["invocations"]) + 1
            except (ValueError, KeyError, TypeError, AttributeError):
                log(f"[{tag}] {ledger} is unreadable; timings of earlier runs are not counted")
                self.total = {}

    @property
    def wall_total(self) -> float:
        return self.wall_before + time.perf_counter() - self.t0

    def add(self, name: str, seconds: float) -> None:
        self.times[name] = self.times.get(name, 0.0) + seconds
        self.total[name] = self.total.get(name, 0.0) + seconds
        self.save()

    def save(self) -> None:
        if self.ledger is not None:
            self.ledger.write_text(json.dumps({"invocations": self.invocations, "wall_s": self.wall_total,
                                               "stage_seconds": self.total}, indent=2) + "\n")

    def run(self, name: str, fn: Callable[[], Any]) -> Any:
        t0 = time.perf_counter()
        self.log(f"[{self.tag}] {name} ...")
        out = fn()
        self.add(name, time.perf_counter() - t0)
        self.log(f"[{self.tag}] {name} done in {self.times[name]:.0f}s")
        return out


def _exit_with_parent(parent: int) -> None:
    """In a worker: exit as soon as the study process is gone (killed with SIGKILL, say), so no orphan keeps
    writing a run folder that a resumed study is about to continue."""
    import threading

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, daemon=True).start()


def run_jobs(job_fn: Callable[..., tuple[Any, dict[str, float]]], jobs: list[dict[str, Any]], workers: int,
             threads: int, stages: StageLedger, first: Callable[[dict[str, Any]], bool] = lambda j: False) -> list[Any]:
    """Run ``job_fn(job, threads, log)`` for every job, in order in this process, or ``workers`` at a time in
    spawned worker processes (the jobs ``first`` picks start first); results come back in job order and each
    job's stage times are added to ``stages``. ``job_fn`` must be importable (a module-level function)."""
    if workers <= 1:
        out = []
        for job in jobs:
            res, times = job_fn(job, 0, stages.log)
            for k, v in times.items():
                stages.add(k, v)
            out.append(res)
        return out
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    per = max(1, threads // workers) if threads else 1
    order = sorted(range(len(jobs)), key=lambda j: not first(jobs[j]))
    t0 = time.perf_counter()
    stages.log(f"[{stages.tag}] {len(jobs)} conditions in {workers} worker processes ({per} torch thread(s) each) ...")
    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"), initializer=_exit_with_parent,
                             initargs=(os.getpid(),)) as pool:
        futs = {j: pool.submit(job_fn, jobs[j], per) for j in order}
        done = {j: f.result() for j, f in futs.items()}
    for j in range(len(jobs)):
        for k, v in done[j][1].items():
            stages.add(k, v)
    stages.add("conditions in parallel (wall)", time.perf_counter() - t0)
    return [done[j][0] for j in range(len(jobs))]


__all__ = ["StageLedger", "run_jobs"]
