"""The planner in the graph: goals over HTTP on the `pocket` scene (a wall across the way
and a closed box), every service a real subprocess behind the real router.

- a goal inside an obstacle, or outside the map, is refused at submission (422) with the reason;
- a goal inside the closed box (free, but enclosed) is refused as unreachable, and the
  robot does not move;
- a goal behind the wall is reached (the straight line goes through the wall), with no
  collision.
"""

import json
import time

import numpy as np
import pytest

from tests.graph_helpers import http, running_graph
from tests.helpers_proc import wait_until

START = np.array([-2.6, 0.0, 0.6])


@pytest.fixture
def graph(tmp_path):
    with running_graph(tmp_path, "scene=pocket", "start=" + ",".join(str(c) for c in START)) as g:
        yield g["base"]


def positions_for(base: str, seconds: float) -> np.ndarray:
    """Robot positions from the gateway's WebSocket (sim.state, decimated) for a while."""
    import websockets.sync.client as wsc
    out = []
    t_end = time.monotonic() + seconds
    with wsc.connect(base.replace("http", "ws") + "/telemetry", open_timeout=10) as ws:
        while time.monotonic() < t_end:
            try:
                msg = json.loads(ws.recv(timeout=1.0))
            except TimeoutError:
                continue
            if msg.get("topic") == "sim.state":
                out.append(np.asarray(msg["body"]["x"], dtype=float)[:3])
    return np.array(out)


def test_goals_refused_unreachable_and_reached_behind_a_wall(graph):
    base = graph
    # 1. inside the wall: refused at submission, with the reason
    code, body = http("POST", f"{base}/goals", {"position": [0.0, 0.0, 0.6], "tolerance": 0.2})
    assert code == 422 and body["detail"][0]["field"] == "position", body
    assert "goal_in_obstacle" in body["detail"][0]["error"], body
    code, body = http("POST", f"{base}/goals", {"position": [40.0, 0.0, 0.6], "tolerance": 0.2})
    assert code == 422 and body["detail"][0]["field"] == "position", body
    assert "outside_map" in body["detail"][0]["error"], body
    # 2. inside the closed box: free, but no route: unreachable, and the robot is not sent anywhere
    code, body = http("POST", f"{base}/goals", {"position": [0.9, 1.1, 0.6], "tolerance": 0.2})
    assert code == 422 and body["detail"][0]["field"] == "position", body
    assert "no_path" in body["detail"][0]["error"], body
    goals = http("GET", f"{base}/goals")[1]
    assert goals[-1]["status"] == "unreachable", goals
    held = positions_for(base, 2.0)
    assert len(held) > 3 and np.linalg.norm(held - START, axis=1).max() < 0.05
    # 3. behind the wall: a route around it, followed to the goal
    code, body = http("POST", f"{base}/goals", {"position": [2.6, 0.0, 0.6], "tolerance": 0.2})
    assert code == 201 and body["status"] == "active" and body["plan_version"] >= 1, body
    gid = body["id"]
    code, plan = http("GET", f"{base}/plan")
    assert code == 200 and plan["ok"] and plan["goal_id"] == gid and len(plan["points"]) > 10
    pts = np.asarray(plan["points"])
    assert np.abs(pts[:, 1]).max() > 0.3  # it goes around the wall, not through it
    status = wait_until(lambda: (s := http("GET", f"{base}/goals/{gid}")[1])["status"] not in ("active", "planning")
                        and s, 120, "the goal finished")
    assert status["status"] == "reached", status
