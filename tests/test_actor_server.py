"""The openpi-protocol actor server and client: same episodes as in process, the real openpi client, bad
input answered with error frames, keys, a server that is gone."""

import numpy as np
import pytest

pytest.importorskip("websockets")
pytest.importorskip("msgpack")

from robosteer.actors.server import ActorServer, ActorConnection  # noqa: E402
from robosteer.actors.wire import packb, unpackb  # noqa: E402
from robosteer.errors import RobosteerError  # noqa: E402
from robosteer.planners import make_planner  # noqa: E402
from robosteer.rollout import RolloutConfig, rollout  # noqa: E402


@pytest.fixture(scope="module")
def server():
    srv = ActorServer("grounded", "127.0.0.1", 0, max_message_bytes=1 << 16).start()
    yield srv
    srv.stop()


def _outcomes(res):
    return [(r.seed, r.success, r.status, r.reason, r.steps, [c.output or c.stage for c in r.calls]) for r in res]


@pytest.mark.parametrize("task,planner", [("ButtonUnmaskSwap", "oracle"), ("MoveCube", "oracle"),
                                          ("ButtonUnmask", "none")])
def test_episodes_through_the_server_equal_in_process(server, task, planner):
    seeds = list(range(20260601, 20260609))
    local = rollout(task, seeds, make_planner(planner), RolloutConfig())
    remote = rollout(task, seeds, make_planner(planner), RolloutConfig(actor=f"ws://127.0.0.1:{server.port}"))
    assert _outcomes(local) == _outcomes(remote)


def test_wire_round_trip_and_refusals():
    obj = {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "b": np.int64(7), "c": [1, "x"]}
    back = unpackb(packb(obj))
    assert np.array_equal(back["a"], obj["a"]) and back["a"].dtype == np.float32 and back["b"] == 7
    with pytest.raises(ValueError, match="unsupported dtype"):
        packb({"o": np.array([object()], dtype=object)})
    with pytest.raises(ValueError, match="over the"):
        unpackb(b"\x00" * 100, max_bytes=10)
    with pytest.raises(ValueError, match="malformed"):
        unpackb(b"\xc1garbage")


def test_connection_errors_are_values_not_crashes():
    s = ActorConnection()
    for bad in ([], {"type": "act"}, {"type": "dance"}, {"type": "reset", "seeds": []}):
        with pytest.raises(ValueError):
            s.handle(bad)
    assert s.handle({"type": "reset", "seeds": [1, 2]}) == {"n": 2}
    with pytest.raises(ValueError, match="shape"):
        s.handle({"type": "act", "state": {"gpos": np.zeros((3, 2))}})
    with pytest.raises(RobosteerError, match="unknown actor"):
        ActorConnection("grounder")


def test_real_openpi_client_talks_to_the_server_and_errors_keep_it_serving(server):
    client_mod = pytest.importorskip("openpi_client.websocket_client_policy")
    c = client_mod.WebsocketClientPolicy(host="127.0.0.1", port=server.port)
    meta = c.get_server_metadata()
    assert meta["actor"] == "grounded" and meta["chunk"] == 1
    assert c.infer({"type": "reset", "seeds": [5]})["n"] == 1
    with pytest.raises(RuntimeError, match="unknown request type"):
        c.infer({"type": "dance"})
    with pytest.raises(RuntimeError, match="over the"):  # oversized: an error frame, not a dropped connection
        c.infer({"type": "reset", "blob": np.zeros(1 << 17, np.uint8), "seeds": [1]})
    state = {"gpos": np.zeros((1, 2)), "gclosed": np.zeros(1, bool), "held": np.full(1, -1),
             "pushing": np.full(1, -1), "done": np.zeros(1, bool), "busy": np.zeros(1, bool)}
    rep = c.infer({"type": "act", "state": state})  # still serving after the errors
    assert rep["actions"].shape == (1, 1, 3) and rep["done"].tolist() == [True]
    c._ws.send("not msgpack")  # a text frame
    assert c._ws.recv().startswith("error:")


def test_robosteer_client_talks_to_a_server_built_on_openpi_wire_format(server):
    """Our client's requests decode with openpi's own msgpack_numpy, and its replies decode with ours."""
    mp = pytest.importorskip("openpi_client.msgpack_numpy")
    req = {"type": "act", "state": {"gpos": np.ones((2, 2))}}
    assert np.array_equal(mp.unpackb(packb(req))["state"]["gpos"], req["state"]["gpos"])
    assert np.array_equal(unpackb(mp.packb(req))["state"]["gpos"], req["state"]["gpos"])


def test_api_key_and_a_server_that_is_gone():
    from robosteer.actors.openpi import RemoteActor

    srv = ActorServer("grounded", "127.0.0.1", 0, api_key="s3cret").start()
    try:
        with pytest.raises(RobosteerError, match="not reachable"):
            RemoteActor(f"ws://127.0.0.1:{srv.port}", retries=0)._connect()
        ok = RemoteActor(f"ws://127.0.0.1:{srv.port}", api_key="s3cret", retries=0)
        ok._connect()
        assert ok.metadata["actor"] == "grounded"
        port = srv.port
    finally:
        srv.stop()
    gone = RemoteActor(f"ws://127.0.0.1:{port}", retries=1, backoff_s=0.01)
    with pytest.raises(RobosteerError, match="not reachable after 2 tries"):
        gone._connect()
    with pytest.raises(RobosteerError, match="no connection"):
        gone.act(None)
