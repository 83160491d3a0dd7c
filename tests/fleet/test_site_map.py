"""One site map for a fleet, real processes behind a real router: observations published under
two robots' keys are both fused by the site map store (`--site`), the site safety service
reloads each new version, and answers each robot's states with the map row and a pair row
against the other robot."""

from __future__ import annotations

import contextlib
import threading
import time

import numpy as np
import pytest

from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode
from tests.helpers_proc import python_module, router, start_process, wait_until

V0 = 0.05 ** 2
POS = (-1.2, 0.0, 0.6)  # a camera looking along +x at the tiny scene's objects


@pytest.mark.slow
def test_site_map_fuses_every_robot_and_reaches_fleet_safety(tmp_path) -> None:
    site = Keys("site", "splatpilot", "site")
    k0, k1 = site.for_robot("r0"), site.for_robot("r1")
    with contextlib.ExitStack() as st:  # every process started is stopped, whatever fails after it
        ep = st.enter_context(router(tmp_path, auth=False))
        store = start_process(python_module("services.map_store", "--connect", ep, "--robot", "site", "--site", "site",
                                            "--scene", "tiny", "--pos-var", str(V0), "--version-hz", "5",
                                            "--fuse-observations", "--map-dir", "off"), tmp_path / "map_store.log")
        st.callback(store.stop)
        safety = start_process(python_module("services.fleet_safety", "--connect", ep, "--robots", "r0,r1",
                                             "--site", "site", "--model", "drone"), tmp_path / "fleet_safety.log")
        st.callback(safety.stop)
        node = st.enter_context(ServiceNode("tester", k0, zenoh_config(connect=[ep])))
        store.wait_for_log("map_store: ready", 60)
        safety.wait_for_log("fleet_safety: ready", 90)
        lock = threading.Lock()
        versions: list[int] = []
        terms: list[dict] = []

        def on_version(b: dict) -> None:
            with lock:
                versions.append(int(b["version"]))

        def on_terms(b: dict) -> None:
            with lock:
                terms.append(b)

        node.subscribe(site.map_version, "map.version", on_version)
        node.subscribe(k0.safety_terms, "safety.terms", on_terms)
        assert site.map_version == k0.map_version == "splatpilot/site/map/version"
        for i, k in enumerate((k0, k1)):  # one observation from each robot, each fused in turn
            node.publish(k.sim_observation, "sim.observation",
                         {"stamp": i + 1, "pose": {"position": list(POS), "yaw": 0.0}})
            wait_until(lambda i=i: any(v >= 2 + i for v in list(versions)), 30, f"observation {i} fused")
        x0 = np.array([-1.2, 0.0, 0.6, 0.2, 0.0, 0.0, 0.0])
        x1 = np.array([-1.2, 0.8, 0.6, 0.0, 0.0, 0.0, 0.0])
        stamp = 0

        def fresh() -> dict | None:
            nonlocal stamp
            stamp += 1
            now = time.time()
            node.publish(k1.sim_state, "sim.state", {"stamp": stamp, "seq": stamp, "x": x1, "t_wall": now})
            node.publish(k0.sim_state, "sim.state", {"stamp": stamp, "seq": stamp, "x": x0, "t_wall": now})
            with lock:
                return next((t for t in terms if t["map_version"] >= 3 and t["pair_robots"]), None)

        t = wait_until(fresh, 30, "terms of the fused version with a pair row", interval=0.05)
        assert t["pair_robots"] == ["r1"] and len(t["pair_A"]) == 1
        assert np.asarray(t["pair_A"]).shape == (1, 4) and t["pair_lower"] == [False]  # r1 has no priority over r0
        assert 0.0 < t["pair_h"][0] < 0.8 - 2 * 0.15
