"""Issue 29 in a running fleet: every process real (the supervisor, the routers with the generated
ACL, the site map store, the site safety service, the simulator, the controller, the gateway), one
robot sent at the nearest stone of stonehenge (no planner: straight at it, the filter the only
guard). Its controller loads the SITE map for its shield under the fleet ACL (map/version and
map/query of <prefix>/<site>/), checks the answers the site safety service marks "check", and never
brakes unchecked: its heartbeat's gauges (heard as the host's watchdog identity) say so. Before
this change the fleet controller had no site map (its map keys were its own robot's, which nobody
serves and the ACL denied) and the site safety service sent no shield field: shield_checks 0."""

import json
import threading
import time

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
def test_a_fleet_controller_checks_its_answers_with_the_site_map_under_the_acl(tmp_path):
    g = generate(1, 1)
    assert g["zenoh"]["auth"] == "acl"
    with fleet_supervisor(g, tmp_path) as fr:
        beats: list[dict] = []
        lock = threading.Lock()
        cfg = zenoh_config(connect=[fr.endpoints["h0"]], connect_timeout_ms=3000)
        cfg.insert_json5("transport/auth/usrpwd", json.dumps({"user": "h0.watchdog",
                                                              "password": fr.users["h0.watchdog"]}))
        with ServiceNode("watchdog", Keys("h0", PREFIX), cfg) as dog:
            def hear(body: dict) -> None:
                with lock:
                    beats.append(body)

            dog.subscribe(f"{PREFIX}/r0/health/controller", "health", hear, count=False)

            def gauges() -> dict:
                with lock:
                    return dict(beats[-1].get("gauges") or {}) if beats else {}

            wait_until(lambda: "shield_checks" in gauges(), 20, "r0's controller's heartbeat with its gauges")
            url = fr.gateway_url()
            goal = _at_the_nearest_stone(g["fleet"]["starts"][0])
            with httpx.Client(base_url=url, timeout=30.0) as c:
                r = c.post("/robots/r0/goals", json={"position": goal, "tolerance": 0.1},
                           headers={"Authorization": f"Bearer {fr.token}"})
                assert r.status_code == 201, r.text
            wait_until(lambda: gauges().get("shield_checks", 0) >= 25, 40,
                       "r0's controller checking its answers near the stone")
            time.sleep(1.0)  # a second more at the stone
            last = gauges()
    assert last["shield_checks"] >= 25 and last["shield_unchecked"] == 0, last
    log = (tmp_path / "logs" / "r0.controller.log").read_text()
    assert "controller: shield map version" in log, log[-2000:]
