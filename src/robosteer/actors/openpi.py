"""A client actor over the openpi policy-server protocol (see :mod:`robosteer.actors.server`).

``RemoteActor("ws://127.0.0.1:8000")`` has the interface of :class:`~robosteer.actors.grounded.GroundedActor`
(``reset``, ``begin``, ``act``, ``abort``, ``done``), so ``MemTableVecEnv(actor=RemoteActor(url))`` and
``robosteer eval --actor ws://...`` run the same episodes through a server. Each call is one request with
every episode's state; the reply's action chunk is executed open-loop (the embedded actor's chunks are one
step). A server that is not there, or goes away, is retried ``retries`` times at the start of a batch of
episodes (``reset``: a fresh connection can start them again); mid-episode the server's actor state is gone
with the connection, so the error is raised, as one clear line.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from robosteer.actors.wire import packb, unpackb
from robosteer.errors import RobosteerError


class RemoteActor:
    def __init__(self, url: str, api_key: str | None = None, retries: int = 3, backoff_s: float = 0.5,
                 timeout_s: float = 30.0):
        self.url = url if url.startswith("ws") else f"ws://{url}"
        self.api_key, self.retries, self.backoff_s, self.timeout_s = api_key, retries, backoff_s, timeout_s
        self._ws = None
        self.metadata: dict[str, Any] = {}
        self._done = np.ones(0, bool)
        self._n = 0

    # ------------------------------------------------------------------ transport
    def _connect(self) -> None:
        from websockets.sync.client import connect

        headers = {"Authorization": f"Api-Key {self.api_key}"} if self.api_key else None
        last: Exception | None = None
        for attempt in range(self.retries + 1):
            try:
                self._ws = connect(self.url, compression=None, max_size=None, additional_headers=headers,
                                   open_timeout=self.timeout_s)
                self.metadata = unpackb(self._ws.recv(timeout=self.timeout_s))
                return
            except Exception as e:  # refused, reset, handshake rejected (e.g. a wrong API key)
                last = e
                self._ws = None
                if attempt < self.retries:
                    time.sleep(self.backoff_s * (2**attempt))
        raise RobosteerError(f"actor server at {self.url} is not reachable after {self.retries + 1} tries: "
                             f"{type(last).__name__}: {str(last)[:160]}")

    def _require(self) -> None:
        if self._ws is None:
            raise RobosteerError(f"actor server at {self.url}: no connection (call reset first)")

    def _call(self, req: dict[str, Any]) -> dict[str, Any]:
        self._require()
        try:
            self._ws.send(packb(req))
            reply = self._ws.recv(timeout=self.timeout_s)
        except Exception as e:
            self._ws = None
            raise RobosteerError(f"actor server at {self.url} went away during {req.get('type')!r}: "
                                 f"{type(e).__name__}: {str(e)[:160]}") from e
        if isinstance(reply, str):
            raise RobosteerError(f"actor server at {self.url} refused {req.get('type')!r}: {reply[:200]}")
        return unpackb(reply)

    def close(self) -> None:
        if self._ws is not None:
            self._ws.close()
            self._ws = None

    # ------------------------------------------------------------------ actor interface
    @staticmethod
    def _state(world: Any) -> dict[str, np.ndarray]:
        return {"gpos": world.gpos.astype(np.float64), "gclosed": world.gclosed.astype(bool),
                "held": world.held.astype(np.int64), "pushing": world.pushing.astype(np.int64),
                "done": world.done.astype(bool), "busy": world.busy.astype(bool)}

    def reset(self, world: Any) -> None:
        seeds = [int(s.seed) for s in world.specs]
        if self._ws is None:
            self._connect()
        try:
            self._call({"type": "reset", "seeds": seeds})
        except RobosteerError:  # one reconnect: a new batch can start on a new connection
            self._connect()
            self._call({"type": "reset", "seeds": seeds})
        self._n = len(seeds)
        self._done = np.ones(self._n, bool)

    @property
    def done(self) -> np.ndarray:
        return self._done

    def begin(self, world: Any, i: int, subgoal: Any) -> bool:
        self._require()
        sg = None if subgoal is None else {"verb": subgoal.verb, "obj": subgoal.obj,
                                           "y": float(subgoal.pixel_yx[0]), "x": float(subgoal.pixel_yx[1])}
        visible = [[a, float(y), float(x)] for a, y, x in world.visible_objects(i)] if subgoal is None else []
        rep = self._call({"type": "begin", "i": int(i), "subgoal": sg, "instruction": world.specs[i].instruction,
                          "visible": visible, "state": self._state(world)})
        self._done = np.asarray(rep["done"], bool)
        return bool(rep["started"])

    def act(self, world: Any) -> np.ndarray:
        self._require()
        rep = self._call({"type": "act", "state": self._state(world)})
        self._done = np.asarray(rep["done"], bool)
        return np.asarray(rep["actions"], np.float64)[:, 0, :]

    def abort(self, mask: np.ndarray) -> None:
        rep = self._call({"type": "abort", "mask": np.asarray(mask, bool)})
        self._done = np.asarray(rep["done"], bool)


__all__ = ["RemoteActor"]
