"""The whole graph, started by the supervisor: a goal over HTTP is reached without
collision; telemetry arrives over the WebSocket and over Zenoh; the safety service
killed mid-run makes the controller brake, the supervisor restarts it, and the goal
is then completed."""

import json
import os
import signal

import numpy as np
import pytest

from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode
from tests.graph_helpers import http as http_status
from tests.graph_helpers import running_graph
from tests.helpers_proc import wait_until

START = "-1.2,0.0,0.6"
GOAL = [-0.85, 0.85, 0.6]  # along the tiny scene's free start circle


def http(method, url, body=None):
    code, out = http_status(method, url, body, timeout=5)
    assert code < 400, (code, out)
    return out


@pytest.fixture
def graph(tmp_path):
    with running_graph(tmp_path, "scene=tiny", f"start={START}", alive_timeout=120) as g:
        yield g


def test_goal_reached_with_telemetry_and_safety_restart(graph, monkeypatch):
    base = f"http://127.0.0.1:{graph['port']}"
    telemetry, collisions = [], []
    # the bus is authenticated and under the generated ACL: watch as the read-only operator
    monkeypatch.setenv("SPLATPILOT_ZENOH_CREDENTIALS", str(graph["log_dir"] / "zenoh-auth" / "operator.json"))
    with ServiceNode("test", Keys("r0"), zenoh_config(connect=[graph["router"]])) as node:
        node.subscribe(node.keys.ctrl_telemetry, "ctrl.telemetry", telemetry.append)
        node.subscribe(node.keys.sim_collision, "sim.collision", collisions.append)
        wait_until(lambda: telemetry, 20, "telemetry over Zenoh")
        # WebSocket stream from the gateway
        import websockets.sync.client as wsc
        with wsc.connect(f"ws://127.0.0.1:{graph['port']}/telemetry", open_timeout=10) as ws:
            msg = json.loads(ws.recv(timeout=10))
            assert isinstance(msg, dict)

        gid = http("POST", f"{base}/goals", {"position": GOAL, "tolerance": 0.2})["id"]
        wait_until(lambda: any(t.get("goal_id") == gid for t in telemetry), 10, "the goal in telemetry")
        # kill the safety service: the controller must brake, never pass the nominal through
        state = json.loads((graph["log_dir"] / "supervisor.state.json").read_text())
        pid = state["services"]["safety"]["pid"]
        os.kill(pid, signal.SIGKILL)
        wait_until(lambda: any(t["status"] == "brake_no_safety" for t in telemetry), 10, "braking without safety")
        brakes = [t for t in telemetry if t["status"] == "brake_no_safety"]
        for t in brakes:  # brake input opposes the velocity (drone / double integrator: x[3:6] = v, u[:3] = a)
            v = np.asarray(t["x"])[3:6]
            assert float(np.asarray(t["u"])[:3] @ v) <= 1e-9
        wait_until(lambda: json.loads((graph["log_dir"] / "supervisor.state.json").read_text())
                   ["services"]["safety"]["pid"] != pid, 30, "safety restarted")
        status = wait_until(lambda: (s := http("GET", f"{base}/goals/{gid}")["status"]) != "active" and s, 90,
                            "goal finished")
        assert status == "reached", http("GET", f"{base}/goals/{gid}")
        assert not collisions
        hs = [t["h_s"] for t in telemetry if t.get("h_s") is not None]
        assert min(hs) >= 0.0
        assert any(t["status"] == "ok" and t["stamp"] > brakes[-1]["stamp"] for t in telemetry)
        health = http("GET", f"{base}/health")
        assert all(health["services"][s]["alive"] for s in ("safety", "controller", "simulator", "map_store"))
