"""Static-shape decode steps replayed as CUDA graphs: the mechanism both planner backends decode with.

A decode step of a small batch is launch-bound on a GPU: dozens of kernels per layer, each a few microseconds of
work and as much again of host time. :class:`GraphSteps` keeps, per shape key, a set of **static buffers** (the
step reads its inputs from them and writes its outputs into them) and, on CUDA, a CUDA graph of one step captured
over those buffers: a replay costs the host a few microseconds whatever the step holds. Elsewhere (or when a
capture fails) the same step runs eagerly, so a CPU test runs the code a GPU replays.

A subclass defines ``_step(st)`` (one step over the state ``st``'s buffers, in place) and builds states through
:meth:`GraphSteps._keep_state`. Kept states are reused least-recently-used first and dropped when their buffers
would pass ``keep_bytes``. Graphs read parameters by address, so in-place optimizer steps are seen by later
replays; whatever else a step depends on (adapter state, compile setting) belongs in the key.

Users: :class:`robosteer.planners.hf.decode.DecodeLoop` (the ``hf`` backend's decode over a static KV cache) and
:class:`robosteer.planners.tiny.graph.TinyDecodeGraph` (the ``tiny`` backend's on-device decode).
"""

from __future__ import annotations

import contextlib
from collections import OrderedDict
from typing import Any, Callable

import torch


def pow2_bucket(n: int) -> int:
    """The next power of two (a coarser bucket than :func:`batch_bucket`: for a small model the padded rows cost
    less than capturing another graph)."""
    return 1 << max(0, (n - 1).bit_length())


def batch_bucket(n: int) -> int:
    """The batch size a decode graph is built for: the next power of two up to 64, then multiples of 64 (a
    rollout's calls shrink as episodes end: 64, 57, 15, 9, 7, 6, ... become four shapes, not ten)."""
    if n <= 64:
        return 1 << max(0, (n - 1).bit_length())
    return -(-n // 64) * 64


class GraphSteps:
    """Kept static states (and their CUDA graphs) by key, and running one step of a state."""

    name = "decode"  # in the warning of a failed capture
    total_captures = 0  # graphs captured by every instance in this process (benchmarks)

    def __init__(self, use_graph: bool, keep_bytes: int = 16 * 2**30):
        self.use_graph = use_graph
        self.graph_error: str | None = None
        self._state: dict[str, Any] | None = None  # the state of the current call
        self._states: "OrderedDict[tuple, dict[str, Any]]" = OrderedDict()  # kept for reuse, least recent first
        self.keep_bytes = keep_bytes  # the kept states' buffers may hold this much (the current: always)
        self.step_context: Callable[[], Any] = contextlib.nullcontext  # entered around every step run or captured
        self.captures = 0  # CUDA graphs captured (a count for benchmarks and tests)
        self.allocations = 0  # sets of static buffers built

    def _step(self, st: dict[str, Any]) -> Any:  # pragma: no cover - defined by subclasses
        raise NotImplementedError

    # ------------------------------------------------------------------ kept states
    def _reuse(self, key: tuple) -> dict[str, Any]:
        """Make the kept state ``key`` current (the most recently used) and return it."""
        self._state = self._states.pop(key)  # out while trimming (never dropped), back in as the most recent
        self._trim(self._state["bytes"])
        self._states[key] = self._state
        return self._state

    def _keep_state(self, key: tuple, nbytes: int, build: Callable[[], dict[str, Any]]) -> dict[str, Any]:
        """The kept state ``key`` if there is one, else ``build()`` (its buffers ``nbytes``), after dropping
        the least recently used states so that the kept ones and it fit ``keep_bytes``."""
        if key in self._states:
            return self._reuse(key)
        self._state = None
        self._trim(nbytes)  # free before allocating
        st = build()
        st.update(key=key, bytes=nbytes, graph=None)
        self.allocations += 1
        self._states[key] = st
        self._state = st
        return st

    def _trim(self, extra: int) -> None:
        """Drop the least recently used kept states until they and ``extra`` more bytes fit ``keep_bytes``."""
        while self._states and sum(st["bytes"] for st in self._states.values()) + extra > self.keep_bytes:
            self._states.popitem(last=False)

    def release(self) -> None:
        """Free every kept state's buffers and graph (training needs the memory; later calls rebuild)."""
        self._state = None
        self._states.clear()

    # ------------------------------------------------------------------ running a step
    def _capture(self, st: dict[str, Any]) -> None:
        """Capture one step of ``st`` (after one warm-up run of it on a side stream)."""
        stream = torch.cuda.Stream()
        stream.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(stream), self.step_context():  # warm-up (and compilation)
            self._step(st)
        torch.cuda.current_stream().wait_stream(stream)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph), self.step_context():
            self._step(st)
        st["graph"] = graph
        self.captures += 1
        GraphSteps.total_captures += 1

    def graphed(self, st: dict[str, Any]) -> bool:
        """Whether ``st``'s steps replay a graph (capturing it now if needed). A step that cannot be captured
        still runs, eagerly, from then on; the reason is said once. The capture's warm-up runs one real step
        over the buffers: a step that advances its own inputs is captured before they are filled."""
        device = next((v.device for v in st.values() if isinstance(v, torch.Tensor)), torch.device("cpu"))
        if not (self.use_graph and device.type == "cuda"):
            return False
        if st["graph"] is None:
            try:
                self._capture(st)
            except Exception as e:  # a step that cannot be captured still decodes, eagerly; said once
                import warnings

                torch.cuda.synchronize()
                self.use_graph = False
                self.graph_error = f"{type(e).__name__}: {str(e).splitlines()[0][:300] if str(e) else ''}"
                warnings.warn(f"{self.name}: CUDA graph capture failed, decoding eagerly ({self.graph_error})")
                return False
        return True

    def run(self, st: dict[str, Any], graphed: bool) -> Any:
        """One step of ``st``: a replay, or the step run eagerly."""
        if graphed:
            st["graph"].replay()
            return None
        with self.step_context():
            return self._step(st)


__all__ = ["GraphSteps", "batch_bucket", "pow2_bucket"]
