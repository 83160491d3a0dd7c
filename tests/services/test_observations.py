"""Observations end to end, real processes behind a real router: simulator (ground-truth RGB +
depth on sim.observation) -> map store (--fuse-observations: the "observation" update op) ->
safety service (reloads the new belief; h_s near the observed splats rises). Rejected updates and
a killed store leave every service on the previous version."""

from __future__ import annotations

import signal
import threading

import numpy as np
import pytest

from services.map_store.service import MapStore
from shared.maps.scenes import make_scene
from shared.params import Params
from shared.perception.belief import frustum_ids
from shared.perception.camera import Camera
from shared.safety.barrier import SafetyBarrier
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.mapwire import fetch_map
from shared.wire.node import ServiceNode
from tests.helpers_proc import python_module, router, start_process, wait_until

KEYS = Keys("r0")
V0 = 0.05 ** 2
POS = (-1.2, 0.0, 0.6)  # the unicycle's camera, looking along +x at the tiny scene's objects
PROBE = [-0.6, 0.0, 0.6]  # a point in front of the observed splats


def _cam(position=POS, yaw=0.0) -> Camera:
    return Camera.looking(np.asarray(position, float), yaw, width=64, height=48, fov_x_deg=60.0)


# ----------------------------------------------------------------------------- the op in process


def test_observation_op_in_process() -> None:
    tiny = make_scene("tiny").map
    store = MapStore(tiny, "scene:tiny", initial_pos_var=V0)
    reply, notice = store.update({"op": "observation", "base_version": 1,
                                  "pose": {"position": list(POS), "yaw": 0.0}})
    assert reply["ok"] is True and notice["version"] == 2, reply
    pv = store.snapshot()[1].pos_var
    ids = frustum_ids(_cam(), tiny.means)
    out = np.setdiff1d(np.arange(len(tiny)), ids)
    assert (pv[out] == np.float32(V0)).all() and (pv[ids] < V0).sum() > 0.5 * len(ids)
    # a store without belief variance has nothing to shrink
    plain = MapStore(tiny, "scene:tiny")
    r, n = plain.update({"op": "observation", "base_version": 1, "pose": {"position": list(POS), "yaw": 0.0}})
    assert r["ok"] is False and "pos-var" in r["error"] and n is None and plain.version == 1


# ----------------------------------------------------------------------------- the processes


@pytest.fixture(scope="module")
def services(tmp_path_factory):
    d = tmp_path_factory.mktemp("obs")
    with router(d) as ep:
        store_args = python_module("services.map_store", "--connect", ep, "--scene", "tiny", "--pos-var", str(V0),
                                   "--persist", str(d / "state"), "--version-hz", "5", "--fuse-observations")
        store = start_process(store_args, d / "map_store.log")
        safety = start_process(python_module("services.safety", "--connect", ep, "--model", "unicycle",
                                             "--height", "0.6"), d / "safety.log")
        node = ServiceNode("tester", KEYS, zenoh_config(connect=[ep])).open()
        procs = {"store": store, "safety": safety}
        try:
            store.wait_for_log("map_store: ready", 60)
            safety.wait_for_log("safety: ready", 90)
            yield {"node": node, "procs": procs, "endpoint": ep, "dir": d, "store_args": store_args}
        finally:
            node.close()
            for p in reversed(list(procs.values())):
                p.stop()


def _risk(node: ServiceNode, points) -> dict:
    (r,) = node.get(KEYS.safety_risk, "safety.risk_query", {"points": np.asarray(points, float)}, timeout=10,
                    reply_kind="safety.risk")
    assert r.get("ok", True), r
    return r


def _summary(node: ServiceNode) -> dict:
    (s,) = node.get(KEYS.map_query, "map.query", {"op": "summary"}, timeout=10)
    assert s["ok"] is True, s
    return s


def test_observations_shrink_the_belief_and_reach_safety(services) -> None:
    node, procs = services["node"], services["procs"]
    p = Params()
    tiny = make_scene("tiny").map
    uncertain = tiny.with_pos_var(np.full(len(tiny), V0, np.float32))
    b0 = SafetyBarrier(uncertain, p.eps, p.beta, p.r_v)
    r0 = _risk(node, [PROBE])
    assert r0["map_version"] == 1 and r0["r_min"][0] == pytest.approx(b0.risk_min(np.array([PROBE]))[0], abs=1e-9)

    seen: dict[str, list] = {"obs": [], "terms": [], "versions": []}
    lock = threading.Lock()

    def keep(name):
        def cb(body):
            with lock:
                seen[name].append(body)
        return cb

    node.subscribe(KEYS.sim_observation, "sim.observation", keep("obs"))
    node.subscribe(KEYS.safety_terms, "safety.terms", keep("terms"))
    node.subscribe(KEYS.map_version, "map.version", keep("versions"))
    sim = start_process(python_module("services.simulator", "--connect", services["endpoint"], "--model", "unicycle",
                                      "--height", "0.6", f"--position={POS[0]},{POS[1]},{POS[2]}", "--heading", "0",
                                      "--scene", "tiny", "--obs-hz", "1", "--rate-hz", "20"),
                        services["dir"] / "simulator.log")
    procs["sim"] = sim
    sim.wait_for_log("simulator: ready", 60)
    obs = wait_until(lambda: list(seen["obs"]), 60, "a sim.observation")[0]
    assert obs["rgb"].shape == (48, 64, 3) and obs["depth"].shape == (48, 64)
    assert obs["rgb"].dtype == np.float32 and 0 <= obs["rgb"].min() and obs["rgb"].max() <= 1
    assert obs["pose"]["position"] == pytest.approx(list(POS)) and obs["pose"]["yaw"] == pytest.approx(0.0)
    assert (obs["depth"] > 0).mean() > 0.5  # the scene fills most of the view
    wait_until(lambda: any(v["version"] >= 3 for v in list(seen["versions"])), 90, "two fused observations")

    version, m = fetch_map(node, KEYS, timeout=30)
    assert version >= 3
    ids = frustum_ids(_cam(), tiny.means)
    out = np.setdiff1d(np.arange(len(tiny)), ids)
    np.testing.assert_array_equal(m.pos_var[out], np.full(len(out), V0, np.float32))  # not seen: unchanged
    assert (m.pos_var[ids] < V0).sum() > 0.5 * len(ids) and (m.pos_var <= np.float32(V0)).all()

    # the safety service reloads the new belief: r_min and h_s near the observed splats rise
    def risk_new():
        r = _risk(node, [PROBE])
        return r if r["map_version"] >= 3 else None

    r1 = wait_until(risk_new, 30, "safety on the new version")
    assert r1["r_min"][0] > r0["r_min"][0] + 1e-3
    h0 = b0.h(np.array(POS))
    term = wait_until(lambda: [t for t in list(seen["terms"]) if t["map_version"] >= 3], 30, "terms of the new map")[-1]
    assert term["h"] > h0 + 1e-5  # at the robot the unseen ground below dominates: a small rise
    assert all(t["h"] == pytest.approx(h0, abs=1e-9) for t in list(seen["terms"]) if t["map_version"] == 1)
    assert "observation" in (services["dir"] / "state" / "updates.jsonl").read_text()


def test_rejected_observation_updates_change_nothing(services) -> None:
    node, procs = services["node"], services["procs"]
    if "sim" in procs:
        assert procs.pop("sim").stop(signal.SIGINT) == 0
    # the fuser drains what is in flight; then the version is stable (unchanged over 3 s of notices)
    last: list[int] = []
    wait_until(lambda: (last.append(_summary(node)["version"]) or (len(last) >= 4 and len(set(last[-4:])) == 1)),
               60, "a stable version", interval=1.0)
    before = _summary(node)
    v = before["version"]
    _, m_before = fetch_map(node, KEYS, timeout=30)
    r_before = wait_until(lambda: (r := _risk(node, [PROBE]))["map_version"] == v and r, 20, "safety caught up")
    bad = [
        ({"op": "observation", "base_version": v - 1, "pose": {"position": list(POS), "yaw": 0.0}}, "stale"),
        ({"op": "observation", "base_version": v}, "pose"),
        ({"op": "observation", "base_version": v, "pose": {"position": [0, 0], "yaw": 0.0}}, "position"),
        ({"op": "observation", "base_version": v, "pose": {"position": list(POS), "yaw": float("nan")}}, "yaw"),
        ({"op": "observation", "base_version": v, "pose": {"position": list(POS), "yaw": 0.0},
          "rgb": np.zeros((10, 10, 3), np.float32)}, "rgb"),
        ({"op": "observation", "base_version": v, "pose": {"position": list(POS), "yaw": 0.0},
          "depth": np.full((48, 64), -1.0, np.float32)}, "depth"),
        ({"op": "observation", "base_version": v, "pose": {"position": [9.0, 9.0, 0.6], "yaw": 0.8}}, "no splat"),
    ]
    for body, msg in bad:
        (r,) = node.get(KEYS.map_update, "map.update", body, timeout=30)
        assert r["ok"] is False and msg in r["error"], (body.get("pose"), r)
    after = _summary(node)
    assert after["version"] == v and after["digest"] == before["digest"]
    _, m_after = fetch_map(node, KEYS, timeout=30)
    assert m_after.equals(m_before)
    r_after = _risk(node, [PROBE])
    assert r_after["map_version"] == v and r_after["r_min"][0] == r_before["r_min"][0]


def test_a_killed_store_leaves_the_last_committed_version(services) -> None:
    node, procs = services["node"], services["procs"]
    before = _summary(node)
    _, m_before = fetch_map(node, KEYS, timeout=30)
    procs["store"].stop(signal.SIGKILL)  # interrupted: no clean shutdown
    r = _risk(node, [PROBE])  # safety keeps answering on the version it has
    assert r["map_version"] == before["version"]
    procs["store"] = start_process(services["store_args"], services["dir"] / "map_store2.log")
    procs["store"].wait_for_log("map_store: ready", 60)
    after = _summary(node)
    assert after["version"] == before["version"] and after["digest"] == before["digest"]
    _, m_after = fetch_map(node, KEYS, timeout=30)
    assert m_after.equals(m_before)
    assert _risk(node, [PROBE])["map_version"] == before["version"]
    # and it still fuses: one more observation is one more version
    (ok,) = node.get(KEYS.map_update, "map.update", {"op": "observation", "base_version": after["version"],
                                                     "pose": {"position": [0.0, -1.2, 0.6], "yaw": np.pi / 2}},
                     timeout=60)
    assert ok["ok"] is True and ok["version"] == after["version"] + 1, ok
    wait_until(lambda: _risk(node, [PROBE])["map_version"] == after["version"] + 1, 30, "safety reloads")
