"""Data parallelism across processes with torch.distributed (``torchrun``, or ``--devices N`` which launches it).

Every trainer follows one scheme, so that N processes compute what one process computes with the same global
batch (up to the order of floating-point sums):

* the work of a step (SFT rows, RL groups, VLA episodes, video clips) is drawn from the step's seed exactly as
  in one process; rank ``r`` takes items ``r, r + N, r + 2N, ...`` of it (:meth:`World.shard`);
* sampling seeds belong to the episode, not to the rank, so the episodes of a step do not depend on N;
* each rank's loss is its share of the global loss: sums over its items divided by the global denominator
  (all rows' tokens, all kept episodes), so the gradients add up (:func:`sync_grads`, an explicit all-reduce
  that works for every loss here, where DDP's averaging assumes equal shares), every rank takes the same
  optimizer step and the models stay identical without broadcasting weights;
* what decides control flow (which RL groups are kept, when a step's draws end) is gathered (:func:`gather`),
  so every rank takes the same branch;
* rank 0 alone writes metrics, TensorBoard, checkpoints and reports; a checkpoint does not depend on N, so a
  run resumes with any N.

With one process (``WORLD_SIZE`` unset or 1) every function here returns at once and the trainers run as they
always did.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import sys
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path
from typing import Any, Iterable, Sequence

import torch

from robosteer.errors import RobosteerError

TIMEOUT_ENV = "ROBOSTEER_DIST_TIMEOUT"  # seconds a collective waits for a slow rank (default 1800)
LAUNCHED_ENV = "ROBOSTEER_LAUNCHED"  # set by --devices: the launcher reports a lost rank, its ranks stay quiet


class RankError(RobosteerError):
    """A user-facing error every rank detects identically (bad N, configs that differ between ranks): rank 0
    prints it, the others exit quietly with the same code."""


class PeerLost(RobosteerError):
    """A collective failed because another rank went away (killed, crashed): this rank stops too."""

    exit_code = 3


def _collective(fn: Any) -> Any:
    """Turn a transport error inside a collective (the peer's socket closed, a timeout) into :class:`PeerLost`."""
    import functools

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except RuntimeError as e:
            import torch.distributed as dist

            transport = isinstance(e, dist.DistError) or any(
                k in str(e) for k in ("gloo", "NCCL", "Connection", "connection", "timed out", "Timed out"))
            if not transport:
                raise
            reason = str(e).splitlines()[0] if str(e) else type(e).__name__
            raise PeerLost(f"lost contact with another rank ({reason[:160]})") from None

    return wrapper


@dataclass(frozen=True)
class World:
    """This process's place among the trainer's processes."""

    rank: int = 0
    size: int = 1
    local_rank: int = 0
    local_size: int = 1

    @property
    def main(self) -> bool:
        """Rank 0: the one that writes files and prints."""
        return self.rank == 0

    def shard(self, n: int) -> list[int]:
        """This rank's items among ``n``: ``rank, rank + size, ...`` (strided, so each rank gets a similar mix)."""
        return list(range(self.rank, n, self.size))


_WORLD = World()
_DEVICE = torch.device("cpu")  # where collectives' tensors live (cuda under nccl)


def world() -> World:
    return _WORLD


def env_size() -> int:
    """``WORLD_SIZE`` as torchrun sets it (1 outside torchrun)."""
    try:
        return max(1, int(os.environ.get("WORLD_SIZE", "1")))
    except ValueError:
        raise RobosteerError(f"WORLD_SIZE={os.environ['WORLD_SIZE']!r} is not a number") from None


def env_rank() -> int:
    """``RANK`` as torchrun sets it (0 outside torchrun): known before the process group is joined."""
    return int(os.environ.get("RANK", "0") or 0)


def init(device: torch.device | None = None) -> World:
    """Join the process group torchrun describes (``RANK``, ``WORLD_SIZE``, ``MASTER_ADDR``...): ``gloo`` on CPU,
    ``nccl`` with one GPU per local rank. Idempotent; a no-op in a single process."""
    global _WORLD, _DEVICE
    size = env_size()
    if size == 1 or _WORLD.size > 1:
        return _WORLD
    import torch.distributed as dist

    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    local_size = int(os.environ.get("LOCAL_WORLD_SIZE", str(size)))
    cuda = device is not None and device.type == "cuda"
    if cuda:
        if local_size > torch.cuda.device_count():
            raise RankError(f"{local_size} processes on this host but torch sees {torch.cuda.device_count()} "
                            f"GPU(s): use --devices {torch.cuda.device_count()} or --device cpu")
        torch.cuda.set_device(local_rank)
        _DEVICE = torch.device("cuda", local_rank)
    timeout = int(os.environ.get(TIMEOUT_ENV, "1800"))
    dist.init_process_group("nccl" if cuda else "gloo", timeout=timedelta(seconds=timeout))
    _WORLD = World(rank, size, local_rank, local_size)
    return _WORLD


def threads(configured: int) -> int:
    """Torch threads for this rank: the configured number, or (0) ``OMP_NUM_THREADS`` (``--devices`` sets it
    to the host's cores shared among its ranks), or those cores shared; 0 (torch's default) in one process."""
    if configured or _WORLD.size == 1:
        return configured
    env = os.environ.get("OMP_NUM_THREADS", "")
    return int(env) if env.isdigit() and int(env) > 0 else max(1, (os.cpu_count() or 1) // _WORLD.local_size)


# -------------------------------------------------------------------------------------------- collectives
@_collective
def sum_(values: Sequence[float]) -> list[float]:
    """Element-wise sum over ranks of a few numbers (float64)."""
    if _WORLD.size == 1:
        return [float(v) for v in values]
    import torch.distributed as dist

    t = torch.tensor([float(v) for v in values], dtype=torch.float64, device=_DEVICE)
    dist.all_reduce(t)
    return t.tolist()


@_collective
def max_(values: Sequence[float]) -> list[float]:
    """Element-wise maximum over ranks of a few numbers (float64)."""
    if _WORLD.size == 1:
        return [float(v) for v in values]
    import torch.distributed as dist

    t = torch.tensor([float(v) for v in values], dtype=torch.float64, device=_DEVICE)
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return t.tolist()


@_collective
def gather(obj: Any) -> list[Any]:
    """Every rank's ``obj`` (picklable), in rank order, on every rank."""
    if _WORLD.size == 1:
        return [obj]
    import torch.distributed as dist

    out: list[Any] = [None] * _WORLD.size
    dist.all_gather_object(out, obj)
    return out


def interleave(parts: list[list[Any]], n: int) -> list[Any]:
    """Undo :meth:`World.shard`: ``parts[r]`` holds items ``r, r + size, ...``; returns the ``n`` items in order."""
    out: list[Any] = [None] * n
    for r, part in enumerate(parts):
        for j, x in zip(range(r, n, len(parts)), part):
            out[j] = x
    return out


def gather_shards(local: list[Any], n: int) -> list[Any]:
    """The ``n`` items of which this rank computed its :meth:`World.shard`, in order, on every rank."""
    return local if _WORLD.size == 1 else interleave(gather(local), n)


@_collective
def barrier() -> None:
    if _WORLD.size > 1:
        import torch.distributed as dist

        dist.barrier()


@_collective
def sync_grads(params: Iterable[torch.nn.Parameter]) -> None:
    """Sum every parameter's gradient over ranks (each rank's loss is its share of the global loss). A
    parameter no rank gave a gradient keeps ``None`` (so an optimizer skips it exactly as in one process); one
    that some ranks did not reach counts zero there."""
    if _WORLD.size == 1:
        return
    import torch.distributed as dist

    params = [p for p in params if p.requires_grad]
    if not params:
        return
    has = torch.tensor([p.grad is not None for p in params], dtype=torch.float32, device=_DEVICE)
    dist.all_reduce(has)
    live = [p for p, h in zip(params, has.tolist()) if h > 0]
    for p in live:
        if p.grad is None:
            p.grad = torch.zeros_like(p)
    if not live:
        return
    flat = torch.cat([p.grad.reshape(-1) for p in live]).to(_DEVICE)
    dist.all_reduce(flat)
    lo = 0
    for p in live:
        n = p.numel()
        p.grad.copy_(flat[lo : lo + n].view_as(p.grad))
        lo += n


# -------------------------------------------------------------------------------------------- checks
def need(items: int, what: str) -> None:
    """Refuse more processes than there is work to share: each rank needs at least one of ``items``."""
    if _WORLD.size > items:
        raise RankError(f"{_WORLD.size} processes but {items} {what}: each needs at least one, so use at most "
                        f"{items} (--devices {items})")


# config fields that say where a rank runs (they may differ between ranks and hosts), not what it computes
HOST_FIELDS = ("threads", "device", "workers")


def agree(cfg: Any) -> None:
    """Refuse to train when the ranks were started with different settings (``cfg``: a config dataclass; its
    :data:`HOST_FIELDS` may differ)."""
    if _WORLD.size == 1:
        return
    from dataclasses import asdict

    fields = {k: v for k, v in asdict(cfg).items() if k not in HOST_FIELDS}
    mine = json.loads(json.dumps(fields, sort_keys=True, default=str))
    every = gather(mine)
    for r, other in enumerate(every):
        diff = sorted(k for k in set(other) | set(every[0]) if other.get(k) != every[0].get(k))
        if diff:
            raise RankError(f"the ranks were started with different settings: rank {r} differs from rank 0 in "
                            f"{', '.join(diff)}")


def report(e: RobosteerError) -> str | None:
    """The line a rank prints for a user-facing error, or None where another prints it: rank 0 prints the
    errors every rank detects, and under ``--devices`` the launcher reports a rank that went away."""
    if _WORLD.size == 1:
        return f"error: {e}"
    if isinstance(e, RankError) and not _WORLD.main:
        return None
    if isinstance(e, PeerLost) and os.environ.get(LAUNCHED_ENV):
        return None
    return f"error: {e}" if isinstance(e, RankError) else f"error: [rank {_WORLD.rank}] {e}"


def shutdown() -> None:
    global _WORLD, _DEVICE
    if _WORLD.size > 1:
        import torch.distributed as dist

        if dist.is_initialized():
            dist.destroy_process_group()
    _WORLD, _DEVICE = World(), torch.device("cpu")


# -------------------------------------------------------------------------------------------- launcher
def strip_devices(argv: list[str]) -> list[str]:
    """``argv`` without ``--devices N`` / ``--devices=N`` (what each launched process is given)."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a == "--devices":
            skip = True
        elif not a.startswith("--devices="):
            out.append(a)
    return out


def launch(n: int, argv: list[str], out: Path | None = None) -> int:
    """Run ``python -m robosteer ARGV`` in ``n`` processes on this host through torchrun (standalone
    rendezvous) and return the exit code: 0, or 2 with one line on stderr when a rank failed (a rank's own
    error is printed by that rank; a rank that died is named here, with the run's last checkpoint)."""
    from torch.distributed.elastic.multiprocessing.errors import ChildFailedError
    from torch.distributed.run import get_args_parser, run

    if n < 1:
        raise RobosteerError(f"--devices must be >= 1, got {n}")
    logging.getLogger("torch.distributed").setLevel(logging.CRITICAL)  # the agent's chatter; failures below
    os.environ.setdefault("OMP_NUM_THREADS", str(max(1, (os.cpu_count() or 1) // n)))
    os.environ[LAUNCHED_ENV] = "1"
    args = get_args_parser().parse_args(["--standalone", "--nproc-per-node", str(n), "--module", "robosteer",
                                         *argv])
    try:
        run(args)
    except ChildFailedError as e:
        fails = sorted(e.failures.items(), key=lambda kv: kv[1].timestamp)
        ours = (RobosteerError.exit_code, PeerLost.exit_code)
        # SIGTERM is how the agent stops the other ranks once one failed: a cause only when nothing else is
        hard = [(r, f) for r, f in fails if f.exitcode not in ours and f.exitcode != -signal.SIGTERM]
        stopped = [(r, f) for r, f in fails if f.exitcode == -signal.SIGTERM]
        if not hard and any(f.exitcode == RobosteerError.exit_code for _, f in fails):
            return 2  # a user-facing error, printed by the rank(s) that found it
        if not hard and not stopped:
            print("error: the ranks lost contact with each other", file=sys.stderr)
            return 2
        rank, failure = (hard or stopped)[0]
        how = (f"was killed by {failure.signal_name()}" if failure.exitcode < 0
               else f"exited with code {failure.exitcode}")
        where = ""
        if out is not None and (out / "last").exists():
            where = f"; its last checkpoint is intact: {(out / 'last').resolve()} (continue with --resume)"
        print(f"error: rank {rank} {how} and the other ranks were stopped{where}", file=sys.stderr)
        return 2
    return 0


__all__ = ["HOST_FIELDS", "PeerLost", "RankError", "World", "agree", "barrier", "env_rank", "env_size", "gather", "gather_shards", "init", "interleave", "launch",
           "max_", "need", "report", "shutdown", "strip_devices", "sum_", "sync_grads", "threads", "world"]
