"""Issue 29 in a running fleet: every process real (the supervisor, the routers with the generated
ACL, the site map store, the site safety service, the simulators, the controllers, the gateway),
two robots, each sent at the stone of stonehenge nearest its start (no planner: straight at it, the
filter the only guard). Each controller loads the SITE map for its shield under the fleet ACL
(map/version and map/query of <prefix>/<site>/), checks the answers the site safety service marks
"check", and never brakes unchecked: their heartbeats' gauges (heard as the host's watchdog
identity) say so. Before
this change the fleet controller had no site map (its map keys were its own robot's, which nobody
serves and the ACL denied) and the site safety service sent no shield field: shield_checks 0."""

import json
import threading
import time
from collections.abc import Callable

import httpx
import numpy as np
import pytest

from deploy.fleet import generate
from shared.maps.scenes import make_scene
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode
from tests.graph_helpers import fleet_supervisor
from tests.helpers_proc import wait_until

PREFIX = "splatpilot"


def _at_the_nearest_stone(start: list[float]) -> list[float]:
    """A goal 1 m past the splat nearest the start at its height (the robot flies into the stone)."""
    means = make_scene("stonehenge").map.means.astype(np.float64)
    p = np.asarray(start, dtype=np.float64)
    level = means[np.abs(means[:, 2] - p[2]) < 0.3]
    near = level[np.argmin(np.linalg.norm(level - p, axis=1))]
    d = (near - p) / np.linalg.norm(near - p)
    return [round(float(v), 4) for v in near + d]


@pytest.mark.slow
def test_fleet_controllers_check_their_answers_with_the_site_map_under_the_acl(tmp_path):
    g = generate(2, 1)
    robots = g["fleet"]["robots"]
    assert g["zenoh"]["auth"] == "acl" and robots == ["r0", "r1"]
    with fleet_supervisor(g, tmp_path) as fr:
        beats: dict[str, dict] = {}
        lock = threading.Lock()
        cfg = zenoh_config(connect=[fr.endpoints["h0"]], connect_timeout_ms=3000)
        cfg.insert_json5("transport/auth/usrpwd", json.dumps({"user": "h0.watchdog",
                                                              "password": fr.users["h0.watchdog"]}))
        with ServiceNode("watchdog", Keys("h0", PREFIX), cfg) as dog:
            def hear(robot: str) -> Callable[[dict], None]:
                def on_beat(body: dict) -> None:
                    with lock:
                        beats[robot] = dict(body.get("gauges") or {})
                return on_beat

            for rid in robots:
                dog.subscribe(f"{PREFIX}/{rid}/health/controller", "health", hear(rid), count=False)

            def gauges() -> dict[str, dict]:
                with lock:
                    return {r: dict(b) for r, b in beats.items()}

            # until its shield map is loaded a controller brakes every "check" (counted unchecked): on a
            # loaded machine the first load (numba kernels from the cache, the index) can lag the heartbeat
            wait_until(lambda: all(gauges().get(r, {}).get("shield_map_loads", 0) >= 1 for r in robots), 60,
                       "each controller's heartbeat with its shield map loaded")
            with httpx.Client(base_url=fr.gateway_url(), timeout=30.0) as c:
                for rid, start in zip(robots, g["fleet"]["starts"], strict=True):
                    r = c.post(f"/robots/{rid}/goals", json={"position": _at_the_nearest_stone(start),
                                                             "tolerance": 0.1},
                               headers={"Authorization": f"Bearer {fr.token}"})
                    assert r.status_code == 201, r.text
            wait_until(lambda: all(gauges()[r].get("shield_checks", 0) >= 25 for r in robots), 40,
                       "each controller checking its answers near its stone")
            time.sleep(1.0)  # a second more at the stones
            last = gauges()
    for rid in robots:
        assert last[rid]["shield_checks"] >= 25 and last[rid]["shield_unchecked"] == 0, last
        log = (tmp_path / "logs" / f"{rid}.controller.log").read_text()
        assert "controller: shield map version" in log, log[-2000:]
