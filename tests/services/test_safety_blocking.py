"""What can block the safety service's per-state path (issue 14: the 2-minute silent stall;
the argument is in docs/design/architecture.md, watchdogs). These pin the facts it rests on:

- Zenoh dispatch: a callback that blocks (a slow safety/risk query, a slow map.version or
  params callback) on the same session does not hold back sim.state deliveries;
- the risk path holds neither the per-state lock nor the GIL (its numba kernel is nogil);
- a map reload (index + both barriers, in the loader thread) holds the GIL only briefly.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest

from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode
from tests.helpers_proc import router

KEYS = Keys("r0")


def test_a_blocked_callback_does_not_hold_back_states(tmp_path: Path) -> None:
    with router(tmp_path) as ep:
        cfg = zenoh_config(connect=[ep])
        with ServiceNode("safety", KEYS, cfg) as svc, ServiceNode("simulator", KEYS, cfg) as sim, \
                ServiceNode("planner", KEYS, cfg) as planner:
            arrivals: list[float] = []
            svc.subscribe(KEYS.sim_state, "sim.state", lambda b: arrivals.append(time.monotonic()))

            def slow_query(body: dict) -> dict:
                time.sleep(1.5)
                return {"r_min": np.zeros(1), "map_version": 1}
            svc.queryable(KEYS.safety_risk, slow_query, kind="safety.risk_query", reply_kind="safety.risk")
            svc.subscribe(KEYS.map_version, "map.version", lambda b: time.sleep(1.5))
            stop = threading.Event()

            def states() -> None:
                i = 0
                while not stop.is_set():
                    i += 1
                    sim.publish(KEYS.sim_state, "sim.state", {"stamp": i, "seq": i, "x": np.zeros(6)})
                    time.sleep(0.02)
            th = threading.Thread(target=states)
            th.start()
            try:
                time.sleep(0.5)
                t_block = time.monotonic()
                sim.publish(KEYS.map_version, "map.version", {"version": 2})
                replies = planner.get(KEYS.safety_risk, "safety.risk_query", {"points": np.zeros((1, 3))}, 5.0)
                assert replies and time.monotonic() - t_block >= 1.4  # the query did block its callback
                time.sleep(0.5)
            finally:
                stop.set()
                th.join()
            during = [t for t in arrivals if t >= t_block - 0.1]
            gaps = np.diff(during)
            print(f"states during the blocked callbacks: {len(during)}, longest gap {gaps.max() * 1e3:.1f} ms")
            assert len(during) > 50 and gaps.max() < 0.3, gaps.max()


def test_the_risk_kernel_releases_the_gil() -> None:
    from shared.safety import barrier_kernels

    assert barrier_kernels._risk_min_batch.targetoptions.get("nogil") is True


@pytest.mark.slow
def test_a_map_reload_holds_the_gil_briefly() -> None:
    from shared.maps.scenes import make_scene
    from shared.params import Params
    from shared.safety.barrier import SafetyBarrier
    from shared.safety.spatial_index import SpatialIndex

    sc = make_scene("stonehenge")
    p = Params()
    SpatialIndex(sc.map)  # compiled / loaded from the cache
    gaps: list[float] = []
    stop = threading.Event()

    def tick() -> None:
        last = time.perf_counter()
        while not stop.is_set():
            time.sleep(0.001)
            now = time.perf_counter()
            gaps.append(now - last)
            last = now
    th = threading.Thread(target=tick)
    th.start()
    try:
        time.sleep(0.1)
        for _ in range(3):  # what SafetyService.load_map does after the fetch
            ix = SpatialIndex(sc.map)
            for _ in range(2):
                SafetyBarrier.from_index(ix, p.eps, p.beta, p.r_v, p.barrier_tol)
    finally:
        stop.set()
        th.join()
    print(f"map reload: longest GIL wait {max(gaps) * 1e3:.1f} ms")
    assert max(gaps) < 0.25
