"""shared.wire: envelope and array encoding, keys, config, and real Zenoh processes."""

from __future__ import annotations

import json
import threading
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from shared.wire.codec import ERROR_KIND, SCHEMA_VERSION, WireError, decode, decode_message, encode
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import Decimator, ServiceNode
from tests.helpers_proc import ROOT, python_module, router, start_process, wait_until

# ----------------------------------------------------------------------------- encoding

ARRAYS = [
    np.arange(12, dtype=np.float32).reshape(3, 4),
    np.linspace(-1, 1, 7, dtype=np.float64),
    np.arange(24, dtype=np.int64).reshape(2, 3, 4),
    np.array([0, 255], dtype=np.uint8),
    np.array([-3, 7], dtype=np.int16),
    np.array([True, False, True]),
    np.array([1 + 2j, -3j], dtype=np.complex128),
    np.array(2.5),  # 0-d
    np.zeros((0, 3), dtype=np.float32),  # empty
    np.arange(12.0).reshape(3, 4).T,  # not C-contiguous
    np.arange(5, dtype=">f8"),  # big-endian
    np.arange(100_000 * 14, dtype=np.float32).reshape(100_000, 14),
]


@pytest.mark.parametrize("arr", ARRAYS, ids=lambda a: f"{a.dtype.str}{list(a.shape)}")
def test_array_round_trip(arr: np.ndarray) -> None:
    body = decode(encode("test.msg", {"a": arr}), "test.msg")
    out = body["a"]
    assert isinstance(out, np.ndarray)
    assert out.dtype == arr.dtype and out.shape == arr.shape
    np.testing.assert_array_equal(out, arr)
    assert not out.flags.writeable  # a view on the payload, no copy


def test_nested_body_round_trip() -> None:
    body = {
        "stamp": 1.25,
        "seq": np.int64(7),
        "flag": np.bool_(True),
        "f32": np.float32(0.5),
        "x": np.arange(4.0),
        "nested": {"list": [np.eye(2), {"deep": [np.arange(3, dtype=np.uint16)]}], "name": "é", "none": None},
        "raw": b"\x00\x01",
        "nan": float("nan"),
    }
    out = decode(encode("sim.state", body), "sim.state")
    assert out["stamp"] == 1.25 and out["seq"] == 7 and type(out["seq"]) is int
    assert out["flag"] is True and out["f32"] == 0.5
    np.testing.assert_array_equal(out["nested"]["list"][0], np.eye(2))
    np.testing.assert_array_equal(out["nested"]["list"][1]["deep"][0], np.arange(3))
    assert out["nested"]["list"][1]["deep"][0].dtype == np.uint16
    assert out["nested"]["name"] == "é" and out["nested"]["none"] is None
    assert out["raw"] == b"\x00\x01" and np.isnan(out["nan"])
    assert decode_message(encode("sim.state", body))[0] == "sim.state"


def _envelope(body: object, v: object = SCHEMA_VERSION, kind: object = "test.msg") -> bytes:
    return msgpack.packb({"v": v, "kind": kind, "body": body}, use_bin_type=True)


def _nd(dtype: object = "<f4", shape: object = (2,), data: object = b"\x00" * 8, **extra: object) -> dict:
    return {"__nd__": True, "dtype": dtype, "shape": list(shape) if isinstance(shape, tuple) else shape,
            "data": data, **extra}


MALFORMED = [
    (b"", "not a msgpack message"),
    (b"\xc1", "not a msgpack message"),
    (encode("test.msg", {"a": 1})[:-1], "not a msgpack message"),
    (encode("test.msg", {"a": 1}) + b"\x00", "not a msgpack message"),  # trailing bytes
    (msgpack.packb([1, "test.msg", {}]), "not an envelope"),
    (msgpack.packb({"v": 1, "body": {}}), "not an envelope"),
    (_envelope({}, v=2), "schema version 2 is not supported"),
    (_envelope({}, v="1"), "schema version must be an integer"),
    (_envelope({}, v=True), "schema version must be an integer"),
    (_envelope({}, kind=""), "kind must be a non-empty string"),
    (_envelope({}, kind=3), "kind must be a non-empty string"),
    (_envelope([1, 2]), "body of 'test.msg' must be a map"),
    (msgpack.packb({"v": 1, "kind": "test.msg", "body": {1: 2}}), "not a msgpack message"),  # non-str key
    (_envelope({"a": _nd(dtype="|O")}), "is not allowed"),
    (_envelope({"a": _nd(dtype="|V8")}), "is not allowed"),
    (_envelope({"a": _nd(dtype="<f4,<f4")}), "is not allowed"),
    (_envelope({"a": _nd(dtype="<M8[s]")}), "is not allowed"),
    (_envelope({"a": _nd(dtype="nope")}), "unknown dtype"),
    (_envelope({"a": _nd(dtype=4)}), "dtype must be a string"),
    (_envelope({"a": _nd(shape=(3,))}), "needs 12 bytes, got 8"),
    (_envelope({"a": _nd(shape=(-1,))}), "non-negative integers"),
    (_envelope({"a": _nd(shape="2")}), "non-negative integers"),
    (_envelope({"a": _nd(data="xxxxxxxx")}), "data must be bytes"),
    (_envelope({"a": _nd(extra=1)}), "needs exactly"),
    (_envelope({"a": {"__nd__": False, "dtype": "<f4", "shape": [0], "data": b""}}), "needs exactly"),
]


@pytest.mark.parametrize("payload,message", MALFORMED, ids=[m for _, m in MALFORMED])
def test_malformed_payload_raises_wire_error(payload: bytes, message: str) -> None:
    with pytest.raises(WireError, match=message):
        decode(payload)


def test_kind_and_required_fields_are_checked() -> None:
    with pytest.raises(WireError, match="wrong kind: expected 'sim.state', got 'ctrl.cmd'"):
        decode(encode("ctrl.cmd", {"stamp": 0.0, "u": [0.0]}), "sim.state")
    with pytest.raises(WireError, match=r"sim.state: missing field\(s\) \['seq', 'x'\]"):
        decode(encode("sim.state", {"stamp": 0.0}))
    assert decode(encode("some.new_kind", {}), "some.new_kind") == {}  # unknown kinds: no field check


@pytest.mark.parametrize(
    "body,message",
    [
        ({"a": np.array([object()])}, "is not allowed"),
        ({"a": np.array(["x"])}, "is not allowed"),
        ({"a": object()}, "cannot encode an object of type object"),
        ({"a": np.complex64(1j)}, "wrap it in an array"),
    ],
)
def test_encode_rejects_what_cannot_travel(body: dict, message: str) -> None:
    with pytest.raises(WireError, match=message):
        encode("test.msg", body)
    with pytest.raises(WireError, match="body must be a dict"):
        encode("test.msg", [1])  # type: ignore[arg-type]


# ----------------------------------------------------------------------------- keys


def test_decimator_slots() -> None:
    d = Decimator(20.0)  # 50 ms slots
    ticks = [i * 0.02 for i in range(500)]  # 10 s at 50 Hz
    due = [t for t in ticks if d.due(t)]
    assert len(due) == 200  # the mean rate is 20 Hz, not less
    assert max(np.diff(due)) <= 0.06 + 1e-9 and min(np.diff(due)) >= 0.04 - 1e-9
    assert d.due(100.0) and not d.due(100.01) and d.due(100.05)  # after a pause: one copy, then slots again
    assert not any(Decimator(0.0).due(t) for t in ticks)
    assert all(Decimator(float("inf")).due(t) for t in ticks)
    with pytest.raises(ValueError, match="nan"):
        Decimator(float("nan"))


def test_keys_layout() -> None:
    k = Keys(robot_id="r0", prefix="splatpilot")
    assert k.sim_state == "splatpilot/r0/sim/state"
    assert k.ctrl_goal == "splatpilot/r0/ctrl/goal"
    assert k.ctrl_goal_status == "splatpilot/r0/ctrl/goal_status"
    assert k.params == "splatpilot/r0/params"
    assert k.map_query == "splatpilot/r0/map/query"
    assert k.alive("gateway") == "splatpilot/r0/alive/gateway"
    assert k.alive_all == "splatpilot/r0/alive/*"
    assert k.service_of("splatpilot/r0/alive/safety") == "safety"
    assert k.service_of("splatpilot/r1/alive/safety") is None
    assert len(set(k.as_dict().values())) == len(k.as_dict())
    for key in k.as_dict().values():
        zenoh.KeyExpr(key)  # every key is a valid key expression
    assert Keys("r7", "fleet").map_version == "fleet/r7/map/version"


@pytest.mark.parametrize("bad", ["", "a/b", "r*", "$r", "r#", "r?", "@r", "r 0"])
def test_keys_reject_bad_ids(bad: str) -> None:
    with pytest.raises(ValueError, match="robot_id"):
        Keys(robot_id=bad)
    with pytest.raises(ValueError, match="prefix"):
        Keys(prefix=bad)
    with pytest.raises(ValueError, match="service"):
        Keys().alive(bad)


# ----------------------------------------------------------------------------- config


def test_zenoh_config_defaults_and_env(monkeypatch: pytest.MonkeyPatch) -> None:
    for var in (
        "SPLATPILOT_ZENOH_CONFIG",
        "SPLATPILOT_ZENOH_CONNECT",
        "SPLATPILOT_ZENOH_LISTEN",
        "SPLATPILOT_ZENOH_MODE",
        "SPLATPILOT_ZENOH_PEER_DICTIONARY",
    ):
        monkeypatch.delenv(var, raising=False)
    c = zenoh_config(connect=["tcp/127.0.0.1:7447"])
    assert json.loads(c.get_json("mode")) == "client"
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False
    assert json.loads(c.get_json("scouting/gossip/enabled")) is False
    peer = zenoh_config(listen=["tcp/127.0.0.1:0"])
    assert json.loads(peer.get_json("mode")) == "peer"
    assert json.loads(peer.get_json("scouting/gossip/enabled")) is True  # finds co-located peers via the router
    assert json.loads(peer.get_json("scouting/gossip/multihop")) is False
    assert json.loads(peer.get_json("transport/auth/usrpwd/dictionary_file")) is None
    monkeypatch.setenv("SPLATPILOT_ZENOH_PEER_DICTIONARY", "/run/peers.txt")
    peer = zenoh_config(listen=["tcp/127.0.0.1:0"])
    assert json.loads(peer.get_json("transport/auth/usrpwd/dictionary_file")) == "/run/peers.txt"
    assert json.loads(zenoh_config(connect=["tcp/127.0.0.1:1"]).get_json("transport/auth/usrpwd/dictionary_file")) \
        is None  # a client checks no one
    monkeypatch.delenv("SPLATPILOT_ZENOH_PEER_DICTIONARY")
    assert json.loads(zenoh_config(listen=["tcp/127.0.0.1:0"], mode="router").get_json("mode")) == "router"
    assert (
        json.loads(zenoh_config(connect=["tcp/127.0.0.1:1"], lease_ms=3000).get_json("transport/link/tx/lease")) == 3000
    )
    with pytest.raises(ValueError, match="mode"):
        zenoh_config(mode="bridge")

    monkeypatch.setenv("SPLATPILOT_ZENOH_CONNECT", "tcp/127.0.0.1:1, tcp/127.0.0.1:2")
    c = zenoh_config(connect=["tcp/127.0.0.1:7447"])
    assert json.loads(c.get_json("connect/endpoints")) == ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"]

    monkeypatch.setenv("SPLATPILOT_ZENOH_CONFIG", str(ROOT / "deploy" / "zenoh-router.json5"))
    c = zenoh_config()
    assert json.loads(c.get_json("mode")) == "router" and json.loads(c.get_json("listen/endpoints")) == [
        "tcp/127.0.0.1:7447"
    ]


@pytest.mark.parametrize("name", ["zenoh-router.json5", "zenoh-client.json5"])
def test_deploy_config_files_load(name: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("SPLATPILOT_ZENOH_CONFIG", raising=False)
    monkeypatch.delenv("SPLATPILOT_ZENOH_CONNECT", raising=False)
    c = zenoh_config(config_file=str(ROOT / "deploy" / name))
    assert json.loads(c.get_json("mode")) in ("router", "client")
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False


def test_zenoh_config_bad_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(ValueError, match="bad.json5"):
        zenoh_config(config_file=str(bad))


# ----------------------------------------------------------------------------- real processes


def test_three_processes_through_router(tmp_path: Path) -> None:
    """Router + two relay processes + this process: test -> a -> b -> test, all in client mode.

    Relay `a` also gets malformed payloads: it survives, counts them exactly, and keeps
    forwarding the good messages.
    """
    keys = Keys("r0")
    k_in, k_mid, k_out = (f"{keys.root}/test/{n}" for n in ("in", "mid", "out"))
    n_good, n_bad = 20, 5
    with router(tmp_path) as endpoint:
        relay_a = start_process(python_module("tests.wire_peer", "--name", "a", "--connect", endpoint,
                                              "--in", k_in, "--out", k_mid), tmp_path / "a.log")
        relay_b = start_process(python_module("tests.wire_peer", "--name", "b", "--connect", endpoint,
                                              "--in", k_mid, "--out", k_out), tmp_path / "b.log")
        with relay_a, relay_b, ServiceNode("tester", keys, zenoh_config(connect=[endpoint])) as node:
            alive: set[str] = set()
            lock = threading.Lock()

            def on_alive(name: str, up: bool) -> None:
                with lock:
                    (alive.add if up else alive.discard)(name)

            node.watch_alive(on_alive)
            wait_until(lambda: {"router", "a", "b"} <= alive, 15, "liveliness of router, a, b")
            assert {"router", "a", "b"} <= node.alive_services()
            with ServiceNode("other", keys, zenoh_config(connect=[endpoint])) as other:  # the liveliness-get path
                wait_until(lambda: {"router", "a", "b"} <= other.alive_services(timeout=1.0), 10, "liveliness get")

            received: list[dict] = []
            done = threading.Event()

            def on_out(body: dict) -> None:
                received.append(body)
                if len(received) >= n_good:
                    done.set()

            node.subscribe(k_out, "test.msg", on_out)
            # The subscriber's declaration reaches the router before our first put (same link, in order),
            # and a's and b's subscribers were declared before their tokens.
            session = node.session
            assert session is not None
            for i in range(n_good):
                node.publish(k_in, "test.msg", {"i": i, "x": np.full(3, i, dtype=np.float32), "hops": []})
                if i < n_bad:
                    session.put(k_in, b"\x00garbage" if i % 2 else encode("test.msg", {"i": -1})[:-2])
            assert done.wait(10), f"received {len(received)} of {n_good}"
            assert sorted(b["i"] for b in received) == list(range(n_good))
            assert all(b["hops"] == ["a", "b"] for b in received)
            np.testing.assert_array_equal(received[-1]["x"], np.full(3, received[-1]["i"], dtype=np.float32))

            stats = node.get(f"{keys.root}/test/a/stats", "test.stats", {}, timeout=5)
            assert stats == [{"ok": True, "forwarded": n_good, "bad": {k_in: n_bad}}]
            assert relay_a.popen.poll() is None  # survived the malformed payloads
            assert "dropped malformed message" in relay_a.log()

            # A malformed query is answered with an error reply, not silence or a crash.
            session_replies = list(session.get(f"{keys.root}/test/b/stats", payload=b"\xc1", timeout=5))
            assert len(session_replies) == 1
            err = decode(session_replies[0].ok.payload.to_bytes(), ERROR_KIND)
            assert err["ok"] is False and "malformed request" in err["error"]
            # No queryable: no replies, no error.
            assert node.get(f"{keys.root}/test/nobody", "test.stats", {}, timeout=2) == []

        assert relay_a.popen.returncode == 0 and relay_b.popen.returncode == 0


def test_queryable_error_reply_and_callback_errors(tmp_path: Path) -> None:
    """In one process, via the router: a raising handler gives {"ok": False, ...}; a raising
    subscriber callback is counted, not propagated."""
    keys = Keys("r0")
    with router(tmp_path) as endpoint, ServiceNode("solo", keys, zenoh_config(connect=[endpoint])) as node:
        def handler(body: dict) -> dict:
            if body.get("boom"):
                raise RuntimeError("boom requested")
            return {"echo": body["n"]}

        node.queryable(f"{keys.root}/test/q", handler, kind="test.q", reply_kind="test.q.reply")
        assert node.get(f"{keys.root}/test/q", "test.q", {"n": 3}, reply_kind="test.q.reply") == [
            {"ok": True, "echo": 3}
        ]
        (err,) = node.get(f"{keys.root}/test/q", "test.q", {"boom": True})
        assert err["ok"] is False and "boom requested" in err["error"]
        (err,) = node.get(f"{keys.root}/test/q", "other.kind", {"n": 1})
        assert "wrong kind" in err["error"]

        calls = threading.Event()

        def bad_callback(body: dict) -> None:
            calls.set()
            raise KeyError("missing")

        node.subscribe(f"{keys.root}/test/cb", None, bad_callback)
        node.publish(f"{keys.root}/test/cb", "test.msg", {})
        assert calls.wait(5)
        wait_until(lambda: node.callback_errors[f"{keys.root}/test/cb"] == 1, 5, "callback error counted")
