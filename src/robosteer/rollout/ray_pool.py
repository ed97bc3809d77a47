"""Rollouts with the envs in Ray workers and the planner batched in this process.

``rollout(..., cfg=RolloutConfig(workers=N))`` (or ``--ray-workers N`` on the CLI) splits the episodes over N
Ray actors, each an :class:`~robosteer.rollout.driver.EpisodeGroup` (env, grounded actor, episode logic). A
round asks every worker, in parallel, to step its episodes until each waits for the planner; the requests of
all workers go to one ``generate`` call here; the completions go back (the loop is
:func:`robosteer.rollout.pool.drive`, shared with the local worker processes). Finished episodes stream back
with each round (``on_done`` fires as they arrive). The episodes are the ones the local driver runs for the same
seeds and sampling seeds (a test compares them), so the trainer and the evaluator switch by configuration
alone.

``ray.init`` connects to ``ROBOSTEER_RAY_ADDRESS`` when set (a cluster), else starts a local Ray with as many
CPUs as workers; the planner stays in the calling process (the GPU, in real use).
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
from typing import Any, Callable, Iterator

from robosteer.errors import RobosteerError
from robosteer.planners.base import Planner, PlannerRequest
from robosteer.rollout.group import EpisodeGroup, RolloutConfig, RolloutStats
from robosteer.rollout.pool import chunks_of, cohorts_for, drive
from robosteer.rollout.episode import EpisodeResult


class _Worker:
    """One Ray actor: an EpisodeGroup, created per rollout call (``start``)."""

    def __init__(self) -> None:
        self.group: EpisodeGroup | None = None

    def start(self, task: str, seeds: list[int], cfg: RolloutConfig, difficulty: str | None, keep_frames: bool,
              record_every: int | None, spec_transform: Any, grounded: bool) -> None:
        self.group = EpisodeGroup(task, seeds, cfg, difficulty, keep_frames, record_every, spec_transform, grounded)

    def step(self, answers: dict[int, Any]) -> tuple[dict[int, PlannerRequest], list[tuple[int, EpisodeResult]]]:
        """Apply the planner's answers, step to the next requests; also return the episodes finished since."""
        self.group.answer(answers)
        reqs = self.group.requests()
        return reqs, self.group.take_finished()

    def close(self) -> tuple[int, int]:
        return self.group.close()


_ACTORS: list[Any] = []


def _ray(workers: int) -> Any:
    try:
        import ray
    except ImportError:
        raise RobosteerError("--ray-workers needs Ray: pip install -e '.[ray]'") from None
    if not ray.is_initialized():
        address = os.environ.get("ROBOSTEER_RAY_ADDRESS")
        kw: dict[str, Any] = {"address": address} if address else {"num_cpus": max(workers, os.cpu_count() or 1)}
        if address:
            _reachable(address)
        try:
            with _stderr_kept_on_success(bool(address)):
                ray.init(include_dashboard=False, log_to_driver=False, ignore_reinit_error=True,
                         logging_level=logging.ERROR, **kw)
        except ConnectionError as e:  # no cluster at the address, or one this client may not join
            if not address:
                raise
            hint = ""
            if type(e).__name__ == "AuthenticationError":
                hint = (" (copy the head's token, `ray get-auth-token` there, to ~/.ray/auth_token here or name its "
                        "file in RAY_AUTH_TOKEN_PATH)")
            raise RobosteerError(f"cannot join the Ray cluster at ROBOSTEER_RAY_ADDRESS={address}: "
                                 f"{_first_sentence(e)}{hint}") from None
    cpus = ray.cluster_resources().get("CPU", 0)
    if workers > cpus:  # an actor that can never be placed would wait forever
        raise RobosteerError(f"--ray-workers {workers} needs {workers} CPUs; the Ray cluster has {cpus:g}")
    return ray


@contextlib.contextmanager
def _stderr_kept_on_success(active: bool) -> Iterator[None]:
    """Hold back what is written to file descriptor 2 inside the block (Ray's C++ client logs each failed
    connection attempt there whatever the log level); write it out if the block succeeds, drop it if it raises
    (the error is then reported in one line)."""
    if not active:
        yield
        return
    import tempfile

    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as held:
        os.dup2(held.fileno(), 2)
        try:
            yield
        except BaseException:
            os.dup2(saved, 2)
            raise
        else:
            os.dup2(saved, 2)
            held.seek(0)
            os.write(2, held.read())
        finally:
            os.close(saved)


def _reachable(address: str, timeout: float = 10.0) -> None:
    """Fail in one line when nothing listens at ``host:port`` (Ray itself retries for minutes)."""
    import socket

    hostport = address.split("://", 1)[-1]
    host, _, port = hostport.rpartition(":")
    if not host or not port.isdigit():
        return  # "auto", "local": Ray resolves those itself
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except OSError as e:
        raise RobosteerError(f"no Ray cluster answers at ROBOSTEER_RAY_ADDRESS={address} ({e.strerror or e}); "
                             "start one with `ray start --head`") from None


def _first_sentence(e: BaseException) -> str:
    text = " ".join(str(e).split())
    return text.split(". ")[0].rstrip(".") or type(e).__name__


def workers(n: int) -> list[Any]:
    """``n`` Ray actors, kept for the process (starting one costs about a second)."""
    ray = _ray(n)
    remote = ray.remote(num_cpus=1)(_Worker)
    while len(_ACTORS) < n:
        _ACTORS.append(remote.remote())
    return _ACTORS[:n]


class _RayWorkers:
    """:class:`robosteer.rollout.pool.Workers` over Ray actors: a send is a remote call, a receive waits for it."""

    def __init__(self, ray: Any, pool: list[Any]):
        self.ray, self.pool, self.pending = ray, pool, {}

    def send(self, w: int, answers: dict[int, Any]) -> None:
        self.pending[w] = self.pool[w].step.remote(answers)

    def recv(self, ws: list[int]) -> list[Any]:
        return self.ray.get([self.pending.pop(w) for w in ws])


def ray_rollout(task: str, seeds: list[int], planner: Planner, cfg: RolloutConfig, difficulty: str | None,
                keep_frames: bool, record_every: int | None, stats: RolloutStats,
                on_done: Callable[[EpisodeResult], None] | None, spec_transform: Callable[[Any], Any] | None,
                record: list | None, sample_seeds: list[int] | None) -> list[EpisodeResult]:
    n = min(cfg.workers, len(seeds))
    ray = _ray(n)
    pool = workers(n)
    chunks = chunks_of(len(seeds), n)
    ray.get([a.start.remote(task, [seeds[i] for i in c], cfg, difficulty, keep_frames, record_every,
                            spec_transform, planner.grounded) for a, c in zip(pool, chunks)])
    res = drive(_RayWorkers(ray, pool), chunks, planner, cfg, stats, on_done, record, sample_seeds,
                cohorts_for(cfg, planner, n))
    for steps, frames in ray.get([a.close.remote() for a in pool]):
        stats.env_steps += steps
        stats.frames_rendered += frames
    return res


__all__ = ["ray_rollout", "workers"]
