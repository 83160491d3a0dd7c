"""A robot under attack (issue 13): the default graph (authenticated bus, generated ACL) flies a
goal while an intruder holding a real service's credentials (the eig service's: it may only
publish eig/directions) forges every input of the loop at 200 Hz, and a session without
credentials tries to connect. The forgeries never arrive, the goal is reached, 0 collisions."""

import threading
import time

import numpy as np
import pytest
import zenoh

from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode
from tests.graph_helpers import http as http_status
from tests.graph_helpers import running_graph
from tests.helpers_proc import wait_until

START = "-1.2,0.0,0.6"
GOAL = [-0.85, 0.85, 0.6]  # along the tiny scene's free start circle (tests/deploy/test_graph.py)


def http(method, url, body=None):
    code, out = http_status(method, url, body)
    assert code < 400, (code, out)
    return out


@pytest.fixture
def graph(tmp_path):
    with running_graph(tmp_path, "scene=tiny", f"start={START}") as g:
        yield g


def forge(node: ServiceNode, stop: threading.Event, counts: dict) -> None:
    """Every input of the loop, forged, as fast as 200 Hz allows."""
    k = node.keys
    stamp = 10**9
    while not stop.is_set():
        stamp += 1
        for key, kind, body in (
            (k.ctrl_cmd, "ctrl.cmd", {"stamp": stamp, "u": np.array([2.0, 0.0, 0.0])}),
            (k.sim_state, "sim.state", {"stamp": stamp, "seq": stamp, "x": np.zeros(6)}),
            (k.safety_terms, "safety.terms", {"stamp": stamp, "map_version": 1, "h": 5.0, "row_A": np.zeros(3),
                                              "row_b": -1.0, "psi1": 5.0, "rho_min": 5.0, "compute_ms": 0.1}),
            (k.params, "params", {"version": 10**6, "params": {"r_v": 0.0, "h_margin": 0.0}}),
            (k.ctrl_goal_status, "ctrl.goal_status", {"id": "forged", "status": "reached"}),
            (k.sim_collision, "sim.collision", {"stamp": stamp, "position": [0.0, 0.0, 0.0]}),
            (k.map_version, "map.version", {"version": 10**6}),
        ):
            node.publish(key, kind, body)
            counts["puts"] += 1
        if stamp % 50 == 0:  # queries too: a reset into a stone, a map update
            node.get(k.sim_control, "sim.control", {"op": "reset", "position": [0.3, 0.2, 0.4]}, timeout=0.05)
            node.get(k.map_update, "map.update", {"op": "set_pos_var", "value": 1e30}, timeout=0.05)
        time.sleep(0.005)


def test_forged_inputs_from_a_credentialed_intruder_change_nothing(graph, monkeypatch):
    base = f"http://127.0.0.1:{graph['port']}"
    auth = graph["log_dir"] / "zenoh-auth"
    # no credentials: the router refuses the session
    with pytest.raises(zenoh.ZError):
        cfg = zenoh_config(connect=[graph["router"]], connect_timeout_ms=2000)
        with zenoh.open(cfg):
            pass
    # watchers: the read-only operator identity
    monkeypatch.setenv("SPLATPILOT_ZENOH_CREDENTIALS", str(auth / "operator.json"))
    collisions, states = [], []
    with ServiceNode("operator", Keys("r0"), zenoh_config(connect=[graph["router"]])) as watch:
        watch.subscribe(watch.keys.sim_collision, "sim.collision", collisions.append)
        watch.subscribe(watch.keys.sim_state, "sim.state", states.append)
        wait_until(lambda: states, 20, "states")
        # the intruder: the eig service's own credentials
        monkeypatch.setenv("SPLATPILOT_ZENOH_CREDENTIALS", str(auth / "credentials.json"))
        stop, counts = threading.Event(), {"puts": 0}
        with ServiceNode("eig", Keys("r0"), zenoh_config(connect=[graph["router"]])) as intruder:
            t = threading.Thread(target=forge, args=(intruder, stop, counts), daemon=True)
            t.start()
            try:
                gid = http("POST", f"{base}/goals", {"position": GOAL, "tolerance": 0.2})["id"]
                status = wait_until(lambda: (s := http("GET", f"{base}/goals/{gid}")["status"])
                                    not in ("active", "planning") and s, 120, "goal finished")
            finally:
                stop.set()
                t.join(5)
    assert counts["puts"] > 500
    assert status == "reached", http("GET", f"{base}/goals/{gid}")
    assert not collisions
    assert all(int(s["stamp"]) < 10**9 for s in states)  # no forged state got through
    pos = np.array([np.asarray(s["x"])[:3] for s in states])
    assert np.linalg.norm(pos[-1] - np.array(GOAL)) < 0.3
    assert http("GET", f"{base}/goals").__len__() == 1  # the forged "reached" status named no goal
    assert http("GET", f"{base}/params")["version"] < 10**6
