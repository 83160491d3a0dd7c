"""shared.wire.mapwire and services.map_store: chunks, digests, the store's rules, and the real
process behind a real router (summary, fetch, region, updates, rejections, restart)."""

from __future__ import annotations

import logging
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from services.map_store.service import MapStore
from shared.maps.digest import base_digest, map_digest
from shared.maps.ply import read_ply, write_ply
from shared.maps.scenes import make_scene
from shared.maps.source import MapSource, load_map
from shared.maps.splatmap import SplatMap
from shared.wire.codec import ERROR_KIND, decode, encode
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.mapwire import (
    MapFetchError,
    fetch_map,
    map_from_arrays,
    map_from_chunks,
    map_to_chunks,
)
from shared.wire.node import ServiceNode
from tests.helpers_proc import python_module, router, start_process, wait_until

KEYS = Keys("r0")


def _random_map(n: int, seed: int = 0, sh_rest: int = 0, pos_var: bool = False, extra: bool = False) -> SplatMap:
    rng = np.random.default_rng(seed)
    return SplatMap(
        means=rng.normal(size=(n, 3)).astype(np.float32), quats=rng.normal(size=(n, 4)).astype(np.float32) + 2,
        log_scales=rng.uniform(-5, -2, (n, 3)).astype(np.float32), opacity_logits=rng.normal(size=n).astype(np.float32),
        sh_dc=rng.normal(size=(n, 3)).astype(np.float32),
        sh_rest=rng.normal(size=(n, sh_rest)).astype(np.float32) if sh_rest else None,
        pos_var=rng.uniform(0, 1e-3, n).astype(np.float32) if pos_var else None,
        extra={"nx": rng.normal(size=n).astype(np.float32), "label": rng.integers(0, 9, n).astype(np.uint8)}
        if extra else {},
    )


# ----------------------------------------------------------------------------- mapwire (in process)


@pytest.mark.parametrize("n,chunk", [(0, 10), (1, 10), (10, 10), (11, 10), (1708, 500)])
@pytest.mark.parametrize("full", [False, True], ids=["plain", "sh_rest+pos_var+extra"])
def test_chunks_round_trip_bitwise(n: int, chunk: int, full: bool) -> None:
    m = _random_map(n, sh_rest=9 if full else 0, pos_var=full, extra=full)
    chunks = map_to_chunks(m, 7, chunk)
    assert len(chunks) == max(1, -(-n // chunk))
    assert [c["k"] for c in chunks] == list(range(len(chunks)))
    assert all(c["version"] == 7 and c["n_total"] == n and c["n_chunks"] == len(chunks) for c in chunks)
    assert ("pos_var" in chunks[0]) == full and ("sh_rest" in chunks[0]) == full
    # through the wire encoding, in a shuffled order
    wired = [decode(encode("reply", {"ok": True, **c})) for c in reversed(chunks)]
    back = map_from_chunks(wired)
    assert back.equals(m)
    assert map_digest(back) == map_digest(m)


def test_map_from_chunks_rejects_inconsistent_sets() -> None:
    m = _random_map(25)
    chunks = map_to_chunks(m, 3, 10)
    with pytest.raises(ValueError, match="chunks 0..2 once each"):
        map_from_chunks(chunks[:2])
    with pytest.raises(ValueError, match="once each"):
        map_from_chunks([chunks[0], chunks[0], chunks[2]])
    with pytest.raises(ValueError, match="different versions"):
        map_from_chunks([chunks[0], {**chunks[1], "version": 4}, chunks[2]])
    with pytest.raises(ValueError, match="starts at row"):
        map_from_chunks([chunks[0], {**chunks[1], "start": 11}, chunks[2]])
    with pytest.raises(ValueError, match="present in some chunks only"):
        map_from_chunks([chunks[0], {**chunks[1], "pos_var": np.zeros(10, np.float32)}, chunks[2]])
    with pytest.raises(ValueError, match="no chunks"):
        map_from_chunks([])


def test_digest_tracks_content() -> None:
    m = _random_map(100, sh_rest=3)
    assert map_digest(m) == map_digest(SplatMap(**{f: np.array(getattr(m, f)) for f in
                                                   ("means", "quats", "log_scales", "opacity_logits", "sh_dc",
                                                    "sh_rest")}))
    pv = np.zeros(100, np.float32)
    assert map_digest(m.with_pos_var(pv)) != map_digest(m)  # none vs zeros: different maps
    pv2 = pv.copy()
    pv2[5] = 1e-4
    assert map_digest(m.with_pos_var(pv2)) != map_digest(m.with_pos_var(pv))
    assert base_digest(m.with_pos_var(pv2)) == base_digest(m)
    means = np.array(m.means)
    means[3, 1] = np.nextafter(means[3, 1], np.float32(10))
    assert base_digest(SplatMap(means, m.quats, m.log_scales, m.opacity_logits, m.sh_dc, m.sh_rest)) != base_digest(m)


def test_map_source_loading(tmp_path: Path) -> None:
    tiny = make_scene("tiny").map
    assert load_map(MapSource(scene="tiny")).equals(tiny)
    path = tmp_path / "tiny.ply"
    write_ply(path, tiny)
    assert load_map(MapSource(ply=str(path))).equals(tiny)
    # rotation as a quaternion or a matrix gives the same map (90 deg about z)
    c = np.sqrt(0.5)
    by_q = load_map(MapSource(scene="tiny", rotation=(c, 0, 0, c), translation=(1, 2, 3), scale=2.0))
    by_m = load_map(MapSource(scene="tiny", rotation=(0, -1, 0, 1, 0, 0, 0, 0, 1), translation=(1, 2, 3), scale=2.0))
    np.testing.assert_allclose(by_q.means, by_m.means, atol=1e-5)
    np.testing.assert_allclose(by_q.means[:, 0], 2 * -tiny.means[:, 1] + 1, atol=1e-5)
    assert len(load_map(MapSource(scene="tiny", min_opacity=0.9))) < len(tiny)
    for bad in (dict(), dict(scene="tiny", ply="x.ply"), dict(scene="tiny", scale=0.0),
                dict(scene="tiny", rotation=(1, 2, 3)), dict(scene="tiny", rotation=(0, 0, 0, 0)),
                dict(scene="tiny", rotation=(1, 0, 0, 0, 1, 0, 0, 0, -1)), dict(scene="tiny", translation=(1, 2)),
                dict(scene="tiny", min_opacity=1.0)):
        with pytest.raises(ValueError):
            MapSource(**bad)


def test_store_refuses_a_persist_dir_of_another_map(tmp_path: Path) -> None:
    m = _random_map(50)
    store = MapStore(m, "a", persist_dir=str(tmp_path))
    reply, _ = store.update({"op": "pos_var", "base_version": 1, "indices": [1], "pos_var": [0.5]})
    assert reply["ok"] and reply["version"] == 2
    assert MapStore(m, "a", persist_dir=str(tmp_path)).version == 2
    with pytest.raises(RuntimeError, match="another map"):
        MapStore(_random_map(50, seed=1), "b", persist_dir=str(tmp_path))
    # a failed write leaves the previous state: no temp files, one pos_var file
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pos_var-0000000002.npy", "state.json", "updates.jsonl"]


def test_store_update_ops_are_a_registry() -> None:
    """A new op (as perception's "observation" will be) is one function in update_ops."""
    store = MapStore(_random_map(10), "x", initial_pos_var=1e-2)
    store.update_ops["halve_all"] = lambda m, body: (np.asarray(m.pos_var) * 0.5).astype(np.float32)
    reply, notice = store.update({"op": "halve_all", "base_version": 1})
    assert reply["ok"] and notice["version"] == 2
    np.testing.assert_array_equal(store.snapshot()[1].pos_var, np.full(10, 5e-3, np.float32))


# ----------------------------------------------------------------------------- the process


def _start_store(tmp_path: Path, endpoint: str, name: str, *args: str):
    return start_process(python_module("services.map_store", "--connect", endpoint, *args), tmp_path / f"{name}.log")


def _wait_alive(node: ServiceNode, service: str, proc, timeout: float = 30.0) -> None:
    def up() -> bool:
        if proc.popen.poll() is not None:
            raise AssertionError(f"{service} exited rc={proc.popen.returncode}:\n{proc.log()}")
        return service in node.alive_services(timeout=0.5)

    wait_until(up, timeout, f"{service} liveliness")


def _summary(node: ServiceNode) -> dict:
    (s,) = node.get(KEYS.map_query, "map.query", {"op": "summary"}, timeout=5)
    assert s["ok"] is True, s
    return s


def _update(node: ServiceNode, body: dict) -> dict:
    (r,) = node.get(KEYS.map_update, "map.update", body, timeout=5)
    return r


@pytest.fixture(scope="module")
def router_endpoint(tmp_path_factory):
    with router(tmp_path_factory.mktemp("router")) as endpoint:
        yield endpoint


@pytest.fixture(scope="module")
def store(tmp_path_factory, router_endpoint):
    """A map store on the tiny scene (region limit 1000 splats, notices at 5 Hz) and a client."""
    d = tmp_path_factory.mktemp("store")
    proc = _start_store(d, router_endpoint, "map_store", "--scene", "tiny", "--persist", str(d / "state"),
                        "--max-region", "1000", "--version-hz", "5")
    with proc, ServiceNode("tester", KEYS, zenoh_config(connect=[router_endpoint])) as node:
        _wait_alive(node, "map_store", proc)
        yield node, proc
        assert proc.popen.poll() is None, proc.log()
        assert proc.stop(signal.SIGINT) == 0, proc.log()


def test_summary_and_fetch_equal_the_scene(store) -> None:
    node, _ = store
    tiny = make_scene("tiny").map
    s = _summary(node)
    assert s["n_splats"] == len(tiny) and s["source"] == "scene:tiny"
    assert isinstance(s["version"], int) and s["version"] >= 1
    lo, hi = tiny.bounds()
    assert s["bounds_min"] == lo.tolist() and s["bounds_max"] == hi.tolist()
    version, m = fetch_map(node, KEYS, chunk_size=500)  # 4 chunks
    assert version == s["version"]
    if not s["has_pos_var"]:  # before any update in this module
        assert m.equals(tiny) and s["digest"] == map_digest(tiny)
    assert m.with_pos_var(None).equals(tiny)
    assert map_digest(m) == s["digest"]
    (whole,) = node.get(KEYS.map_query, "map.query", {"op": "whole"}, timeout=5)
    assert whole["n_chunks"] == 1 and map_from_arrays(whole).equals(m)


def test_region_query(store) -> None:
    node, _ = store
    tiny = make_scene("tiny").map
    lo, hi = [0.1, 0.0, 0.3], [0.5, 0.4, 1.0]
    (r,) = node.get(KEYS.map_query, "map.query", {"op": "region", "lo": lo, "hi": hi}, timeout=5)
    assert r["ok"] is True
    mask = np.all((tiny.means >= np.float32(lo)) & (tiny.means <= np.float32(hi)), axis=1)
    assert 0 < r["n"] == mask.sum() < 1000
    np.testing.assert_array_equal(r["indices"], np.flatnonzero(mask))
    assert r["indices"].dtype == np.int64
    assert map_from_arrays(r).with_pos_var(None).equals(tiny.subset(mask))
    # too many splats for a region reply: an error that points at chunks
    (big,) = node.get(KEYS.map_query, "map.query", {"op": "region", "lo": [-9, -9, -9], "hi": [9, 9, 9]}, timeout=5)
    assert big["ok"] is False and "chunk" in big["error"]
    for bad in ({"lo": [0, 0], "hi": [1, 1, 1]}, {"lo": [1, 1, 1], "hi": [0, 0, 0]},
                {"lo": [0, 0, float("nan")], "hi": [1, 1, 1]}, {"lo": "abc", "hi": [1, 1, 1]}, {"hi": [1, 1, 1]}):
        (e,) = node.get(KEYS.map_query, "map.query", {"op": "region", **bad}, timeout=5)
        assert e["ok"] is False, bad


def test_valid_updates_bump_the_version_and_are_announced(store) -> None:
    node, _ = store
    notices: list[dict] = []
    lock = threading.Lock()

    def on_notice(body: dict) -> None:
        with lock:
            notices.append(body)

    node.subscribe(KEYS.map_version, "map.version", on_notice)
    v0 = _summary(node)["version"]
    idx = np.array([0, 5, 7, 1707], dtype=np.int64)
    vals = np.array([1e-4, 2e-4, 0.0, 3e-2], dtype=np.float32)
    r = _update(node, {"op": "pos_var", "base_version": v0, "indices": idx, "pos_var": vals})
    assert r["ok"] is True and r["version"] == v0 + 1, r
    wait_until(lambda: any(n["version"] == v0 + 1 for n in list(notices)), 5, "map.version notice")
    note = next(n for n in notices if n["version"] == v0 + 1)
    assert note["digest"] == r["digest"] and note["n_splats"] == 1708
    s = _summary(node)
    assert s["version"] == v0 + 1 and s["has_pos_var"] is True and s["digest"] == r["digest"]
    version, m = fetch_map(node, KEYS, chunk_size=1000)
    assert version == v0 + 1
    expect = np.zeros(1708, np.float32)
    expect[idx] = vals
    np.testing.assert_array_equal(m.pos_var, expect)

    r2 = _update(node, {"op": "pos_var_scale", "base_version": v0 + 1, "indices": [0, 1707], "factor": 0.5})
    assert r2["ok"] is True and r2["version"] == v0 + 2, r2
    _, m2 = fetch_map(node, KEYS)
    expect[[0, 1707]] *= np.float32(0.5)
    np.testing.assert_array_equal(m2.pos_var, expect)
    # periodic notices keep coming for late joiners (5 Hz here), never an older version after a newer
    wait_until(lambda: sum(n["version"] == v0 + 2 for n in list(notices)) >= 3, 5, "periodic notices")
    versions = [n["version"] for n in list(notices)]
    assert versions == sorted(versions)


BAD_UPDATES = [
    ("stale version", lambda v: {"op": "pos_var", "base_version": v - 1, "indices": [0], "pos_var": [1.0]},
     "unknown/stale version"),
    ("future version", lambda v: {"op": "pos_var", "base_version": v + 5, "indices": [0], "pos_var": [1.0]},
     "unknown/stale version"),
    ("no base_version", lambda v: {"op": "pos_var", "indices": [0], "pos_var": [1.0]}, "base_version"),
    ("shape mismatch", lambda v: {"op": "pos_var", "base_version": v, "indices": [0, 1], "pos_var": [1.0]},
     "expected 2 values"),
    ("2-D values", lambda v: {"op": "pos_var", "base_version": v, "indices": np.array([0, 1]),
                              "pos_var": np.ones((2, 1))}, "1-D"),
    ("NaN", lambda v: {"op": "pos_var", "base_version": v, "indices": [0, 1], "pos_var": [1.0, float("nan")]},
     "non-finite"),
    ("inf", lambda v: {"op": "pos_var", "base_version": v, "indices": [0], "pos_var": np.array([np.inf])},
     "non-finite"),
    ("negative", lambda v: {"op": "pos_var", "base_version": v, "indices": [3], "pos_var": [-1e-6]}, "negative"),
    ("too large for f4", lambda v: {"op": "pos_var", "base_version": v, "indices": [3], "pos_var": [1e300]},
     "too large"),
    ("index out of range", lambda v: {"op": "pos_var", "base_version": v, "indices": [1708], "pos_var": [1.0]},
     "out of range"),
    ("negative index", lambda v: {"op": "pos_var", "base_version": v, "indices": [-1], "pos_var": [1.0]},
     "out of range"),
    ("duplicate index", lambda v: {"op": "pos_var", "base_version": v, "indices": [4, 4], "pos_var": [1.0, 2.0]},
     "duplicates"),
    ("float indices", lambda v: {"op": "pos_var", "base_version": v, "indices": np.array([1.0]), "pos_var": [1.0]},
     "integers"),
    ("empty", lambda v: {"op": "pos_var", "base_version": v, "indices": [], "pos_var": []}, "empty"),
    ("string values", lambda v: {"op": "pos_var", "base_version": v, "indices": [0], "pos_var": "1.0"}, "pos_var"),
    ("factor 0", lambda v: {"op": "pos_var_scale", "base_version": v, "indices": [0], "factor": 0.0}, "factor"),
    ("factor > 1", lambda v: {"op": "pos_var_scale", "base_version": v, "indices": [0], "factor": 1.5}, "factor"),
    ("factor NaN", lambda v: {"op": "pos_var_scale", "base_version": v, "indices": [0], "factor": float("nan")},
     "factor"),
    ("unknown op", lambda v: {"op": "observation_v0", "base_version": v}, "op: expected one of"),
    ("bool version", lambda v: {"op": "pos_var", "base_version": True, "indices": [0], "pos_var": [1.0]},
     "base_version"),
]


def test_rejected_updates_change_nothing(store) -> None:
    node, proc = store
    before = _summary(node)
    _, m_before = fetch_map(node, KEYS)
    for name, make, message in BAD_UPDATES:
        r = _update(node, make(before["version"]))
        assert r["ok"] is False, name
        assert message in r["error"], (name, r["error"])
    after = _summary(node)
    assert after["version"] == before["version"] and after["digest"] == before["digest"]
    _, m_after = fetch_map(node, KEYS)
    assert m_after.equals(m_before)
    assert proc.popen.poll() is None


def test_fetch_starts_over_when_the_map_changes_mid_fetch(store) -> None:
    """Updates race a fetch of 18 small chunks: fetch_map notices the version change, starts
    over, and returns a consistent map (pos_var[0] holds the version that wrote it)."""
    node, _ = store
    retried = threading.Event()

    class OnRetry(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            if "starting over" in record.getMessage():
                retried.set()

    handler = OnRetry(logging.INFO)
    mw_log = logging.getLogger("splatpilot.mapwire")
    old_level = mw_log.level
    mw_log.setLevel(logging.INFO)
    mw_log.addHandler(handler)
    stop = threading.Event()

    def updater() -> None:
        while not stop.is_set() and not retried.is_set():
            v = _summary(node)["version"]
            _update(node, {"op": "pos_var", "base_version": v, "indices": [0], "pos_var": [float(v + 1)]})

    thread = threading.Thread(target=updater)
    try:
        thread.start()
        version, m = fetch_map(node, KEYS, chunk_size=100, tries=50)
    finally:
        stop.set()
        thread.join(10)
        mw_log.removeHandler(handler)
        mw_log.setLevel(old_level)
    assert retried.is_set()
    assert m.pos_var[0] == np.float32(version)  # (fetch_map also checked the digest of that version)
    assert m.with_pos_var(None).equals(make_scene("tiny").map)


def test_malformed_payloads_get_error_replies_and_the_service_lives(store) -> None:
    node, proc = store
    session = node.session
    assert session is not None
    payloads = [b"\xc1", b"", encode("map.update", {"no_op": 1}), encode("sim.control", {"op": "pause"}),
                encode("map.update", {"op": 3, "base_version": 1})]
    for key in (KEYS.map_update, KEYS.map_query):
        for payload in payloads:
            replies = list(session.get(key, payload=payload, timeout=5))
            assert len(replies) == 1, (key, payload)
            err = decode(replies[0].ok.payload.to_bytes())
            assert err["ok"] is False and err["error"], (key, payload, err)
        (e,) = node.get(key, "map.query" if key == KEYS.map_query else "map.update", {"op": "nope"}, timeout=5)
        assert e["ok"] is False and "op" in e["error"]
    (e,) = node.get(KEYS.map_query, "map.query", {"op": "chunk", "k": 99, "chunk_size": 500}, timeout=5)
    assert e["ok"] is False and "k:" in e["error"]
    (e,) = node.get(KEYS.map_query, "map.query", {"op": "chunk", "k": 0, "chunk_size": 10**9}, timeout=5)
    assert e["ok"] is False and "chunk_size" in e["error"]
    assert decode(encode(ERROR_KIND, {"ok": False, "error": "x"}))  # the error kind decodes
    assert _summary(node)["n_splats"] == 1708 and proc.popen.poll() is None


def test_restart_serves_the_same_version_and_pos_var(tmp_path: Path, router_endpoint: str) -> None:
    state = tmp_path / "state"
    keys = Keys("r0", prefix="restart")  # apart from the module's store
    common = ("--scene", "tiny", "--persist", str(state), "--prefix", "restart")
    with ServiceNode("tester2", keys, zenoh_config(connect=[router_endpoint])) as node:
        first = _start_store(tmp_path, router_endpoint, "first", *common, "--pos-var", "1e-3")
        with first:
            _wait_alive(node, "map_store", first)
            (s,) = node.get(keys.map_query, "map.query", {"op": "summary"}, timeout=5)
            assert s["version"] == 1 and s["has_pos_var"] is True
            v = 1
            for body in ({"op": "pos_var", "indices": [2, 9], "pos_var": [0.25, 0.0]},
                         {"op": "pos_var_scale", "indices": np.arange(0, 1708, 3), "factor": 0.5}):
                (r,) = node.get(keys.map_update, "map.update", {**body, "base_version": v}, timeout=5)
                assert r["ok"] is True, r
                v = r["version"]
            v1, m1 = fetch_map(node, keys)
            assert v1 == 3 and m1.pos_var[2] == np.float32(0.25) and m1.pos_var[9] == 0.0
            assert m1.pos_var[1] == np.float32(1e-3) and m1.pos_var[3] == np.float32(np.float32(1e-3) * 0.5)
            assert first.stop(signal.SIGTERM) == 0, first.log()
        wait_until(lambda: "map_store" not in node.alive_services(timeout=0.5), 10, "first store gone")
        second = _start_store(tmp_path, router_endpoint, "second", *common, "--pos-var", "0.5")
        with second:
            _wait_alive(node, "map_store", second)
            v2, m2 = fetch_map(node, keys)
            assert v2 == v1 and m2.equals(m1)  # the persisted belief wins over --pos-var
            (s2,) = node.get(keys.map_query, "map.query", {"op": "summary"}, timeout=5)
            assert s2["digest"] == map_digest(m1)
            (r,) = node.get(keys.map_update, "map.update",
                            {"op": "pos_var", "base_version": v2, "indices": [1], "pos_var": [1.0]}, timeout=5)
            assert r["ok"] is True and r["version"] == v2 + 1
            assert second.stop(signal.SIGINT) == 0, second.log()
    assert (state / "state.json").exists() and len((state / "updates.jsonl").read_text().splitlines()) == 3


def test_large_map_transfers(tmp_path: Path, router_endpoint: str) -> None:
    """500K splats (SH degree 1) in 50K chunks, through the router, bitwise equal."""
    n = 500_000
    path = tmp_path / "big.ply"
    write_ply(path, _random_map(n, seed=3, sh_rest=9))
    expect = read_ply(path)
    keys = Keys("r0", prefix="big")
    proc = _start_store(tmp_path, router_endpoint, "big", "--ply", str(path), "--prefix", "big")
    with proc, ServiceNode("tester3", keys, zenoh_config(connect=[router_endpoint])) as node:
        _wait_alive(node, "map_store", proc)
        t0 = time.perf_counter()
        version, m = fetch_map(node, keys, timeout=30)
        elapsed = time.perf_counter() - t0
        assert version == 1 and len(m) == n and m.equals(expect)
        assert elapsed < 15, f"fetch took {elapsed:.1f} s"
        (r,) = node.get(keys.map_query, "map.query", {"op": "whole"}, timeout=5)
        assert r["ok"] is False and "chunks" in r["error"]
        assert proc.stop() == 0


def test_fetch_without_a_store_fails_fast(router_endpoint: str) -> None:
    keys = Keys("r0", prefix="nobody")
    with ServiceNode("tester4", keys, zenoh_config(connect=[router_endpoint])) as node:
        with pytest.raises(MapFetchError, match="no reply"):
            fetch_map(node, keys, timeout=2)
