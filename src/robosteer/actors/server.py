"""``robosteer serve-actor``: any registered low-level actor behind the openpi policy-server protocol.

Protocol (openpi's websocket policy server): on connect the server sends its metadata (msgpack); then each
binary frame from the client is one msgpack request and gets one msgpack reply; a request the server cannot
serve gets a *text* frame with the error (openpi's client raises it) and the connection stays open. Requests
are maps with a ``type``:

* ``reset``  ``{"seeds": [int]}`` -> ``{"n": N}``: new episodes (the actor's noise is seeded per episode);
* ``begin``  ``{"i", "subgoal": {"verb", "obj", "y", "x"} | None, "instruction", "visible": [[str, y, x]]}``
  -> ``{"started": bool, "done": [N] bool}``: start a subgoal (pixel space) in episode ``i``;
* ``act``    ``{"state": {"gpos" [N,2], "gclosed", "held", "pushing", "done", "busy" [N]}}`` ->
  ``{"actions": [N, 1, 3] float64, "done": [N] bool}``: the next action chunk of every episode (the embedded
  actor replans every step, so its chunks are one step long);
* ``abort``  ``{"mask": [N] bool}`` -> ``{"done": [N]}``.

Safety: binds 127.0.0.1 by default, optional API key (``Authorization: Api-Key KEY``, openpi's header),
a message-size cap, and msgpack only: nothing is ever unpickled.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from robosteer.actors.grounded import GroundedActor
from robosteer.actors.wire import packb, unpackb
from robosteer.coords import Subgoal
from robosteer.errors import RobosteerError

ACTORS = {"grounded": GroundedActor}
PROTOCOL = "openpi-websocket/robosteer-actor-1"


@dataclass
class _Spec:
    seed: int
    instruction: str = ""


@dataclass
class WorldView:
    """What an actor reads of the world, rebuilt from the client's messages (no simulator on the server)."""

    specs: list[_Spec]
    gpos: np.ndarray
    gclosed: np.ndarray
    held: np.ndarray
    pushing: np.ndarray
    done: np.ndarray
    busy: np.ndarray
    visible: dict[int, list[tuple[str, float, float]]] = field(default_factory=dict)

    @classmethod
    def empty(cls, seeds: list[int]) -> "WorldView":
        n = len(seeds)
        return cls([_Spec(int(s)) for s in seeds], np.zeros((n, 2)), np.zeros(n, bool), np.full(n, -1),
                   np.full(n, -1), np.zeros(n, bool), np.zeros(n, bool))

    @property
    def n(self) -> int:
        return len(self.specs)

    def visible_objects(self, i: int) -> list[tuple[str, float, float]]:
        return self.visible.get(i, [])

    def update(self, state: dict[str, Any]) -> None:
        n = self.n
        for name, shape in (("gpos", (n, 2)), ("gclosed", (n,)), ("held", (n,)), ("pushing", (n,)),
                            ("done", (n,)), ("busy", (n,))):
            if name not in state:
                raise ValueError(f"state is missing {name!r}")
            arr = np.asarray(state[name])
            if arr.shape != shape:
                raise ValueError(f"state[{name!r}] has shape {arr.shape}, expected {shape}")
            setattr(self, name, arr.astype(getattr(self, name).dtype))


class ActorConnection:
    """One client's episodes: the actor and its view of the world. Pure request -> reply (testable alone)."""

    def __init__(self, actor: str = "grounded"):
        if actor not in ACTORS:
            from robosteer.registry import did_you_mean

            raise RobosteerError(f"unknown actor {actor!r}{did_you_mean(actor, list(ACTORS))}")
        self.actor = ACTORS[actor]()
        self.view: WorldView | None = None

    def handle(self, req: Any) -> dict[str, Any]:
        if not isinstance(req, dict) or "type" not in req:
            raise ValueError("a request is a map with a 'type' (reset, begin, act, abort)")
        kind = req["type"]
        if kind == "reset":
            seeds = req.get("seeds")
            if not isinstance(seeds, (list, np.ndarray)) or not len(seeds):
                raise ValueError("reset needs a non-empty 'seeds' list")
            self.view = WorldView.empty([int(s) for s in seeds])
            self.actor.reset(self.view)
            return {"n": self.view.n}
        if self.view is None:
            raise ValueError(f"{kind!r} before 'reset'")
        v = self.view
        if kind == "begin":
            i = int(req.get("i", -1))
            if not 0 <= i < v.n:
                raise ValueError(f"episode index {i} outside 0..{v.n - 1}")
            if "state" in req:
                v.update(req["state"])
            v.specs[i].instruction = str(req.get("instruction", ""))
            v.visible[i] = [(str(a), float(y), float(x)) for a, y, x in req.get("visible", [])]
            sg = req.get("subgoal")
            sub = None if sg is None else Subgoal(str(sg["verb"]), str(sg["obj"]), float(sg["y"]), float(sg["x"]),
                                                  "pixel")
            ok = bool(self.actor.begin(v, i, sub))
            return {"started": ok, "done": self.actor.done.copy()}
        if kind == "act":
            v.update(req.get("state", {}))
            actions = self.actor.act(v).astype(np.float64)[:, None, :]  # float64: bit-equal to in-process
            return {"actions": actions, "done": self.actor.done.copy()}
        if kind == "abort":
            mask = np.asarray(req.get("mask"), bool)
            if mask.shape != (v.n,):
                raise ValueError(f"abort mask has shape {mask.shape}, expected ({v.n},)")
            self.actor.abort(mask)
            return {"done": self.actor.done.copy()}
        raise ValueError(f"unknown request type {kind!r} (reset, begin, act, abort)")


class ActorServer:
    """A websocket server of one actor kind; each connection gets its own :class:`ActorConnection`."""

    def __init__(self, actor: str = "grounded", host: str = "127.0.0.1", port: int = 8000,
                 api_key: str | None = None, max_message_bytes: int = 16 << 20):
        ActorConnection(actor)  # check the name now, with one clear error
        self.actor, self.host, self.port = actor, host, port
        self.api_key, self.max_message_bytes = api_key, max_message_bytes
        self._server = None
        self.metadata = {"protocol": PROTOCOL, "actor": actor, "action_dim": 3, "chunk": 1,
                         "max_message_bytes": max_message_bytes}

    def _process_request(self, connection, request):
        if self.api_key is None:
            return None
        if request.headers.get("Authorization", "") != f"Api-Key {self.api_key}":
            from http import HTTPStatus

            return connection.respond(HTTPStatus.UNAUTHORIZED, "missing or wrong API key\n")
        return None

    def _serve_connection(self, ws) -> None:
        from websockets.exceptions import ConnectionClosed

        conn = ActorConnection(self.actor)
        ws.send(packb(self.metadata))
        while True:
            try:
                msg = ws.recv()
            except ConnectionClosed:
                return
            try:
                if isinstance(msg, str):
                    raise ValueError("text frames are not requests (send msgpack bytes)")
                reply = packb(conn.handle(unpackb(msg, self.max_message_bytes)))
            except Exception as e:  # a bad request gets an error frame; the server keeps serving
                try:
                    ws.send(f"error: {type(e).__name__}: {e}")
                except ConnectionClosed:
                    return
                continue
            try:
                ws.send(reply)
            except ConnectionClosed:
                return

    def _bind(self) -> None:
        from websockets.sync.server import serve

        # the transport limit sits above the protocol's, so an oversized request gets an error frame
        self._server = serve(self._serve_connection, self.host, self.port, compression=None,
                             max_size=self.max_message_bytes * 2 + 1024, process_request=self._process_request)
        self.port = self._server.socket.getsockname()[1]

    def start(self) -> "ActorServer":
        """Serve in a background thread; ``self.port`` is the bound port (pass 0 for any free one)."""
        self._bind()
        threading.Thread(target=self._server.serve_forever, daemon=True).start()
        return self

    def serve_forever(self) -> None:
        self._bind()
        try:
            self._server.serve_forever()
        finally:
            self.stop()

    def stop(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._server = None


__all__ = ["ACTORS", "ActorServer", "ActorConnection", "WorldView"]
