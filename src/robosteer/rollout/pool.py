"""Rollouts with the envs in worker processes on this host and the planner batched in this process.

:func:`drive` is the loop both kinds of workers share (Ray actors, :mod:`robosteer.rollout.ray_pool`, and the
local processes here): a round asks every worker to apply its episodes' answers and step them until each waits
for the planner; every worker's requests go to one ``generate``; the completions go back. Finished episodes
stream back with each round. The episodes are the ones the local driver runs for the same seeds and sampling
seeds (tests compare them).

``RolloutConfig(procs=N)`` (``robosteer train --procs N``) runs the envs in N processes of this host, each an
:class:`~robosteer.rollout.group.EpisodeGroup` with its share of the episodes. Each frame crosses the pipe once:
a request names the frames it shows, and the frames this process has not yet seen travel with it, pooled to the
planner's own input size when the planner has one (``Planner.frame_size``: the tiny planner reads 64 px), or
to ``RolloutConfig.frame_size`` when that is set (kept frames too: the SFT dataset build stores 64 px frames).
A finished episode's kept frames and video frames are named the same way (most were sent with its requests). The
processes (fresh interpreters) are started once and kept for the process. A worker that dies stops the rollout with a
one-line error; the run's last checkpoint is left as it was.
"""

from __future__ import annotations

import atexit
import gc
import os
import socket
import subprocess
import sys
import traceback
from dataclasses import replace
from multiprocessing.connection import Connection, wait
from typing import Any, Callable, Protocol

from robosteer.errors import RobosteerError
from robosteer.planners.base import Planner, PlannerRequest
from robosteer.planners.prompt import digest, downsample, keep_on
from robosteer.rollout.episode import EpisodeResult
from robosteer.rollout.group import EpisodeGroup, RolloutConfig, RolloutStats, answer_round

Reply = tuple[dict[int, PlannerRequest], list[tuple[int, EpisodeResult]]]  # a worker's requests and finished


class Workers(Protocol):
    """What :func:`drive` needs of a set of workers: hand worker ``w`` its answers (and let it step), and collect
    the ``(requests, finished)`` of workers ``ws`` by worker-local index."""

    def send(self, w: int, answers: dict[int, Any]) -> None: ...

    def recv(self, ws: list[int]) -> list[Reply]: ...


def chunks_of(n_episodes: int, n_workers: int) -> list[list[int]]:
    """The episode indices each worker runs: contiguous runs of nearly equal length, so the K episodes of an RL
    group (consecutive, one seed) mostly share a worker, where episodes in the same state share their frames."""
    base, extra = divmod(n_episodes, n_workers)
    out, start = [], 0
    for w in range(n_workers):
        n = base + (w < extra)
        out.append(list(range(start, start + n)))
        start += n
    return out


def drive(workers: Workers, chunks: list[list[int]], planner: Planner, cfg: RolloutConfig, stats: RolloutStats,
          on_done: Callable[[EpisodeResult], None] | None, record: list | None,
          sample_seeds: list[int] | None, cohorts: int = 1) -> list[EpisodeResult]:
    """Rounds until every worker's episodes are done; results in episode order.

    ``cohorts = 2`` splits the workers in two halves that take turns: while the planner answers one half's
    requests the other half's envs step, so env time hides behind planner time (worth it where the planner runs
    on a GPU; on a CPU the two compete for the cores). Each episode's requests are the same either way."""
    results: list[EpisodeResult | None] = [None] * sum(len(c) for c in chunks)
    seed_of = None if sample_seeds is None else dict(enumerate(sample_seeds))
    ws = list(range(len(chunks)))
    groups = [g for g in (ws[k::cohorts] for k in range(max(1, min(cohorts, len(ws))))) if g]
    for w in ws:
        workers.send(w, {})
    live = list(groups)
    while live:
        for co in list(live):
            reqs: dict[int, PlannerRequest] = {}
            for w, (worker_reqs, finished) in zip(co, workers.recv(co)):
                c = chunks[w]
                for j, res in finished:
                    results[c[j]] = res
                    if on_done is not None:
                        on_done(res)
                for j, r in worker_reqs.items():
                    reqs[c[j]] = r
            if not reqs:
                live.remove(co)
                continue
            outs = answer_round(planner, reqs, cfg, stats, seed_of)
            if record is not None:
                for i, comp in outs.items():
                    record[i].append((reqs[i], comp))
            for w in co:
                workers.send(w, {j: outs[i] for j, i in enumerate(chunks[w]) if i in outs})
    return [r for r in results if r is not None]


def _map_frames(r: Any, fn: Callable[[Any], Any]) -> Any:
    """Episode result ``r`` with each kept frame and video frame passed through ``fn`` (a worker names them by
    id, this process turns the ids back into frames)."""
    if r.frames:
        r = replace(r, frames={k: fn(f) for k, f in r.frames.items()})
    if r.video:
        r = replace(r, video=[fn(f) for f in r.video])
    return r


# ---------------------------------------------------------------------- the worker process
class _Packer:
    """Worker side: requests with their frames named by id; each frame sent once per rollout, pooled to
    ``size`` px when given."""

    def __init__(self, size: int | None):
        self.size = size
        self.ids: dict[int, int] = {}  # id(frame) -> frame id
        self.alive: list[Any] = []  # the frames named, kept alive so their ids stay unique
        self.pools: dict[int, tuple[Any, Any]] = {}  # id(image) -> (pooled image, its digest) of frames named

    def _frame(self, f: Any, new: dict[int, Any]) -> int:
        k = self.ids.get(id(f))
        if k is None:
            k = self.ids[id(f)] = len(self.alive)
            self.alive.append(f)
            new[k] = self.pooled(f)
        return k

    def pooled(self, f: Any) -> Any:
        """The frame as sent: pooled to ``size`` px when given, with the digest of those pixels computed here
        (what :func:`~robosteer.planners.prompt.frame_key` reads: the planner's process finds identical requests by it)."""
        if self.size is None or not hasattr(f, "image"):
            return f
        done = self.pools.get(id(f.image))  # frames of episodes in the same state share their image
        if done is None:
            small = f.image if f.image.shape[0] == self.size else downsample(f.image, self.size)
            done = self.pools[id(f.image)] = (small, digest(small))
        small, key = done
        g = f if small is f.image else replace(f, image=small)
        keep_on(g, "_small", small)
        keep_on(g, "_key", (small, key))  # what frame_key finds (and so does the planner's process)
        return g

    def results(self, finished: list[tuple[int, EpisodeResult]], new: dict[int, Any]) -> list[tuple[int, Any]]:
        """Finished episodes with their kept frames and video frames named by id like the requests' (the frames
        not sent yet go into ``new``; a video without ``record_every`` is the kept frames again, sent once)."""
        return [(j, _map_frames(r, lambda f: self._frame(f, new))) for j, r in finished]

    def pack(self, reqs: dict[int, PlannerRequest], finished: list[tuple[int, EpisodeResult]]) -> tuple:
        """(requests, finished episodes, the frames first named here) of one step, frames named by id."""
        new: dict[int, Any] = {}
        packed = {i: replace(r, window=[self._frame(f, new) for f in r.window],
                             keyframes=[self._frame(f, new) for f in r.keyframes]) for i, r in reqs.items()}
        return packed, self.results(finished, new), new


def _serve(fd: int) -> None:
    """A worker process's main loop (started by :class:`EnvProcesses`)."""
    conn = Connection(fd)
    group: EpisodeGroup | None = None
    packer = _Packer(None)
    while True:
        try:
            msg, arg = conn.recv()
        except EOFError:
            return
        try:
            if msg == "start":
                gc.disable()  # as in this process's rollout (driver.collector_paused): on again at "close"
                task, seeds, cfg, difficulty, keep_frames, record_every, spec_transform, grounded, size = arg
                group = EpisodeGroup(task, seeds, cfg, difficulty, keep_frames, record_every, spec_transform,
                                     grounded)
                packer = _Packer(size)
                reply: Any = None
            elif msg == "step":
                group.answer(arg)
                reqs = group.requests()
                reply = packer.pack(reqs, group.take_finished())
            elif msg == "close":
                reply = group.close()
                group, packer = None, _Packer(None)
                gc.enable()
            else:  # "exit"
                conn.send(("ok", None))
                return
            conn.send(("ok", reply))
        except BaseException as e:  # said in one line by the parent
            last = traceback.extract_tb(e.__traceback__)[-1]
            conn.send(("error", f"{type(e).__name__}: {e} ({os.path.basename(last.filename)}:{last.lineno})"))


# ---------------------------------------------------------------------- this process's side
def _child_env() -> dict[str, str]:
    """This process's environment, with this robosteer first on the path and one thread per worker. The
    folders this process added to its import path (its working directory, a user's task module's) come too,
    so a worker imports what a ``module:Class`` task names as this process did; the interpreter's own folders
    it finds by itself."""
    import robosteer

    src = os.path.dirname(os.path.dirname(os.path.abspath(robosteer.__file__)))
    own = {os.path.abspath(p) for p in (sys.prefix, sys.base_prefix, sys.exec_prefix)}
    added = [os.path.abspath(p or os.getcwd()) for p in sys.path
             if not any(os.path.abspath(p or os.getcwd()).startswith(o) for o in own)]
    path = os.pathsep.join(dict.fromkeys(p for p in (src, *added, os.environ.get("PYTHONPATH", "")) if p))
    return {**os.environ, "PYTHONPATH": path, "OMP_NUM_THREADS": "1"}


class EnvProcesses:
    """``n`` worker processes, each holding one EpisodeGroup per rollout."""

    def __init__(self, n: int):
        # fresh interpreters (not fork: this process may hold a CUDA context and torch's thread pools), each
        # reading its messages from one end of a socket pair
        self.conns, self.procs = [], []
        for _ in range(n):
            mine, theirs = socket.socketpair()
            fd = theirs.fileno()
            p = subprocess.Popen([sys.executable, "-c", f"from robosteer.rollout.pool import _serve; _serve({fd})"],
                                 pass_fds=(fd,), env=_child_env())
            theirs.close()
            self.conns.append(Connection(mine.detach()))
            self.procs.append(p)
        self.frames: list[dict[int, Any]] = [{} for _ in range(n)]
        self.broken = False

    def __len__(self) -> int:
        return len(self.procs)

    def _post(self, w: int, message: tuple[str, Any]) -> None:
        try:
            self.conns[w].send(message)
        except (BrokenPipeError, OSError):
            self._died(w)

    def _collect(self, ws: list[int]) -> list[Any]:
        """The replies of workers ``ws`` (waiting on all at once); a worker that dies or fails raises in one
        line."""
        replies: dict[int, Any] = {}
        pending = {self.conns[w]: w for w in ws}
        while pending:
            for c in wait(list(pending), timeout=1.0):
                w = pending.pop(c)
                try:
                    kind, value = c.recv()
                except (EOFError, OSError):
                    self._died(w)
                if kind == "error":
                    self.broken = True
                    raise RobosteerError(f"env worker {w}: {value}")
                replies[w] = value
            for c, w in list(pending.items()):
                if self.procs[w].poll() is not None and not c.poll():
                    self._died(w)
        return [replies[w] for w in ws]

    def _ask(self, messages: list[tuple[str, Any]]) -> list[Any]:
        """Send worker ``w`` message ``w``, then collect every reply."""
        for w, m in enumerate(messages):
            self._post(w, m)
        return self._collect(list(range(len(messages))))

    def _died(self, w: int) -> None:
        self.broken = True
        p = self.procs[w]
        try:
            code = p.wait(timeout=1.0)
        except subprocess.TimeoutExpired:
            code = None
        raise RobosteerError(f"env worker process {w} (pid {p.pid}) died (exit code {code}); the rollout "
                             "stopped, the run's last checkpoint is intact (--resume continues it)")

    def start(self, chunks: list[list[int]], task: str, seeds: list[int], cfg: RolloutConfig,
              difficulty: str | None, keep_frames: bool, record_every: int | None, spec_transform: Any,
              grounded: bool, size: int | None) -> None:
        local = replace(cfg, procs=0)
        self.frames = [{} for _ in self.conns]
        self._ask([("start", (task, [seeds[i] for i in c], local, difficulty, keep_frames, record_every,
                              spec_transform, grounded, size)) for c in chunks])

    def send(self, w: int, answers: dict[int, Any]) -> None:
        self._post(w, ("step", answers))

    def recv(self, ws: list[int]) -> list[Reply]:
        out = []
        for w, (packed, finished, new) in zip(ws, self._collect(ws)):
            frames = self.frames[w]
            frames.update(new)
            reqs = {j: replace(r, window=[frames[k] for k in r.window], keyframes=[frames[k] for k in r.keyframes])
                    for j, r in packed.items()}
            out.append((reqs, [(j, _map_frames(r, frames.__getitem__)) for j, r in finished]))
        return out

    def close(self, n: int) -> list[tuple[int, int]]:
        self.frames = [{} for _ in self.conns]
        return self._ask([("close", None)] * n)

    def shutdown(self) -> None:
        for c in self.conns:
            try:
                c.send(("exit", None))
            except (BrokenPipeError, OSError):
                pass
        for p in self.procs:
            try:
                p.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                p.kill()


_POOL: EnvProcesses | None = None


def env_processes(n: int) -> EnvProcesses:
    """``n`` worker processes, kept for this process (starting one costs about a second)."""
    global _POOL
    if _POOL is not None and (_POOL.broken or len(_POOL) < n):
        _POOL.shutdown()
        _POOL = None
    if _POOL is None:
        _POOL = EnvProcesses(n)
    return _POOL


@atexit.register
def _shutdown() -> None:
    if _POOL is not None:
        _POOL.shutdown()


def cohorts_for(cfg: RolloutConfig, planner: Planner, n_workers: int) -> int:
    """``cfg.cohorts``, or by itself (0): two where the planner runs on a GPU and there are two workers or more
    (env time then hides behind planner time), else one."""
    if cfg.cohorts:
        return cfg.cohorts
    dev = getattr(planner, "device", None)
    return 2 if n_workers >= 2 and getattr(dev, "type", "cpu") == "cuda" else 1


def process_rollout(task: str, seeds: list[int], planner: Planner, cfg: RolloutConfig, difficulty: str | None,
                    keep_frames: bool, record_every: int | None, stats: RolloutStats,
                    on_done: Callable[[EpisodeResult], None] | None, spec_transform: Callable[[Any], Any] | None,
                    record: list | None, sample_seeds: list[int] | None) -> list[EpisodeResult]:
    n = min(cfg.procs, len(seeds))
    pool = env_processes(n)
    chunks = chunks_of(len(seeds), n)
    # the frames sent: cfg.frame_size when given (then kept frames too), else the planner's own size for the
    # requests (kept frames go into videos: full size)
    size = cfg.frame_size or (None if keep_frames else getattr(planner, "frame_size", None))
    pool.start(chunks, task, seeds, cfg, difficulty, keep_frames, record_every, spec_transform, planner.grounded,
               size)
    res = drive(pool, chunks, planner, cfg, stats, on_done, record, sample_seeds, cohorts_for(cfg, planner, n))
    for steps, frames in pool.close(n):
        stats.env_steps += steps
        stats.frames_rendered += frames
    return res


__all__ = ["EnvProcesses", "Workers", "chunks_of", "cohorts_for", "drive", "env_processes", "process_rollout"]
