"""The planner under a parameter storm (issue 33 item 4), real processes on a real router: the
map store (stonehenge, 100K splats: a risk grid takes seconds) and the planner; this test process
is the gateway (it publishes the parameter sets) and the simulator (the robot's position).

40 parameter sets in 4 s, each with another r_v (each needs a new grid):
- the planner's heartbeat never stops (the build runs without the GIL, off its thread): no gap
  over 1 s, where a whole-grid numba call held it for the length of a build;
- the builds coalesce: superseded builds are cancelled (its grid_cancelled gauge), and a plan
  asked right after the storm is made on the newest set, within about one build, not after
  the builds of the older sets;
- a goal far outside the map is answered at once (outside_map), without waiting for a grid.
"""

from __future__ import annotations

import re
import threading
import time
from pathlib import Path

import numpy as np

from shared.params import Params
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode
from tests.helpers_proc import child_env, python_module, router, start_process, wait_until

KEYS = Keys("r0")
START = [-5.0, 0.0, 1.0]
GOAL = [-3.0, 4.0, 1.0]
STORM = 40


def test_a_parameter_storm_coalesces_and_the_heartbeat_goes_on(tmp_path: Path) -> None:
    with router(tmp_path) as ep:
        store = start_process(python_module("services.map_store", "--connect", ep, "--robot", "r0",
                                            "--scene", "stonehenge"), tmp_path / "map_store.log", env=child_env())
        planner = start_process(python_module("services.planner", "--connect", ep, "--robot", "r0",
                                              "--model", "double_integrator"), tmp_path / "planner.log",
                                env=child_env())
        with store, planner, ServiceNode("gateway", KEYS, zenoh_config(connect=[ep])) as gw:
            beats: list[tuple[float, dict]] = []
            gw.watch_health(lambda b: beats.append((time.monotonic(), b)) if b.get("service") == "planner" else None)
            stop = threading.Event()

            def robot() -> None:  # the simulator's monitor stream: where the robot is
                while not stop.wait(0.05):
                    gw.publish(KEYS.sim_state_slow, "sim.state", {"stamp": time.time_ns(), "seq": 0,
                                                                    "x": START + [0.0] * 3})

            threading.Thread(target=robot, daemon=True).start()
            try:
                planner.wait_for_log("planner: ready", timeout=60)
                first = planner.wait_for_log("built in", timeout=60)  # the first grid, once the robot is seen
                build_s = float(re.findall(r"built in (\d+) ms", first)[-1]) / 1e3
                epoch = "storm"
                t0 = time.monotonic()
                for v in range(2, STORM + 2):
                    prm = Params().updated(r_v=0.10 + 0.002 * v)
                    gw.publish(KEYS.params, "params", {"version": v, "params": prm.as_dict(), "epoch": epoch})
                    time.sleep(0.1)
                t_last = time.monotonic()
                reply = gw.get(KEYS.plan_request, "plan.request", {"goal_id": "after-storm", "goal": GOAL,
                                                                   "start": START}, timeout=60,
                               reply_kind="plan.path")
                took = time.monotonic() - t_last
                assert reply and "error" not in reply[0], reply
                body = reply[0]
                assert body["params_version"] == STORM + 1, body  # made on the newest set
                # one build of the newest set (plus the plan), not the older sets' builds first
                assert took < 1.5 * build_s + 2.0, (took, build_s)
                t_far = time.monotonic()
                far = gw.get(KEYS.plan_request, "plan.request", {"goal_id": "far", "goal": [9e4, -9e4, 9e4],
                                                                 "start": START}, timeout=10, reply_kind="plan.path")
                assert far and far[0]["reason"] == "outside_map" and time.monotonic() - t_far < 1.0, far
                wait_until(lambda: beats and beats[-1][0] > time.monotonic() - 0.5, 5, "a fresh heartbeat")
            finally:
                stop.set()
            during = [t for t, _ in beats if t >= t0 - 1.0]
            gaps = np.diff(during)
            assert len(during) > 20 and gaps.max() < 1.0, (len(during), float(gaps.max()) if len(gaps) else None)
            gauges = beats[-1][1]["gauges"]
            print(f"storm: plan {took:.2f} s after the last set (a build: {build_s:.2f} s), "
                  f"heartbeat gap max {gaps.max():.2f} s, gauges {gauges}")
            assert gauges["grid_cancelled"] >= 1, gauges  # superseded builds were dropped
            assert gauges["grid_builds"] <= STORM // 4, gauges  # not one build per set
