"""The loop's direct links under the ACL (issue 33 item 1). The default graph runs simulator, safety
and controller as Zenoh peers linked directly. An intruder holding a loop identity (the safety
service's own credentials, valid on the peers' usrpwd dictionary) opens a session on every listener
a loop peer has (read from each process's SPLATPILOT_ZENOH_LISTEN) and forges, at 200 Hz, full
acceleration commands, states, a "reached" goal status, and pauses the simulator. None of it
applies: the goal is reached, 0 collisions, the simulator never paused, no forged goal in GET /goals.
"""

from __future__ import annotations

import contextlib
import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode
from tests.graph_helpers import http, running_graph
from tests.helpers_proc import wait_until

START = "-1.2,0.0,0.6"
GOAL = [-0.85, 0.85, 0.6]  # along the tiny scene's free start circle (tests/deploy/test_graph.py)
LOOP = ("simulator", "safety", "controller")

pytestmark = pytest.mark.slow


def listeners(log_dir: Path) -> dict[str, str]:
    """Each loop peer's listener endpoints, from its environment (the supervisor's state names the pids)."""
    state = json.loads((log_dir / "supervisor.state.json").read_text())
    out = {}
    for name in LOOP:
        env = Path(f"/proc/{state['services'][name]['pid']}/environ").read_bytes().split(b"\0")
        found = [e.split(b"=", 1)[1].decode() for e in env if e.startswith(b"SPLATPILOT_ZENOH_LISTEN=")]
        if found and found[0] not in ("", "none"):
            out[name] = found[0]
    return out


def forge(node: ServiceNode, stop: threading.Event, counts: dict) -> None:
    k = node.keys
    stamp = 10**9
    while not stop.is_set():
        stamp += 1
        for key, kind, body in (
            (k.ctrl_cmd, "ctrl.cmd", {"stamp": stamp, "u": np.array([2.0, 0.0, 0.0])}),
            (k.sim_state, "sim.state", {"stamp": stamp, "seq": stamp, "x": np.zeros(6)}),
            (k.ctrl_goal_status, "ctrl.goal_status", {"id": "forged", "status": "reached"}),
        ):
            with contextlib.suppress(Exception):
                node.publish(key, kind, body)
                counts["puts"] += 1
        if stamp % 20 == 0:
            with contextlib.suppress(Exception):
                node.get(k.sim_control, "sim.control", {"op": "pause"}, timeout=0.05)
        time.sleep(0.005)


def test_a_loop_identity_on_the_peers_own_listeners_changes_nothing(tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    with running_graph(tmp_path, "scene=tiny", f"start={START}", "model=double_integrator") as g:
        auth = g["log_dir"] / "zenoh-auth"
        password = json.loads((auth / "credentials.json").read_text())["users"]["safety"]
        eps = listeners(g["log_dir"])
        assert eps, "the loop's peers listen somewhere"
        monkeypatch.setenv("SPLATPILOT_ZENOH_CREDENTIALS", str(auth / "operator.json"))
        collisions: list[dict] = []
        with ServiceNode("operator", Keys("r0"), zenoh_config(connect=[g["router"]])) as watch:
            watch.subscribe(watch.keys.sim_collision, "sim.collision", collisions.append)
            monkeypatch.delenv("SPLATPILOT_ZENOH_CREDENTIALS")
            stop, counts, threads, intruders = threading.Event(), {"puts": 0}, [], []
            for _, ep in sorted(eps.items()):
                cfg = zenoh_config(connect=[ep], mode="client", connect_timeout_ms=2000)
                cfg.insert_json5("transport/auth/usrpwd", json.dumps({"user": "safety", "password": password}))
                node = ServiceNode("safety", Keys("r0"), cfg)
                try:
                    node.open()
                except (zenoh.ZError, RuntimeError, TimeoutError):
                    continue  # refused at the listener: nothing to forge through
                intruders.append(node)
                threads.append(threading.Thread(target=forge, args=(node, stop, counts), daemon=True))
            assert intruders, f"the intruder got a session on none of {eps} (the test proves nothing)"
            for t in threads:
                t.start()
            try:
                time.sleep(1.0)
                code, body = http("POST", f"{g['base']}/goals", {"position": GOAL, "tolerance": 0.2})
                assert code == 201, body
                gid = body["id"]
                status = wait_until(lambda: (s := http("GET", f"{g['base']}/goals/{gid}")[1]["status"])
                                    not in ("pending", "active", "planning") and s, 60, "the goal to finish")
            finally:
                stop.set()
                for t in threads:
                    t.join(5)
                for node in intruders:
                    node.close()
            assert counts["puts"] > 100
            assert status == "reached", http("GET", f"{g['base']}/goals/{gid}")
            assert not collisions, collisions[:3]
            goals = http("GET", f"{g['base']}/goals")[1]
            assert "forged" not in json.dumps(goals), goals
            sim = wait_until(lambda: watch.get(watch.keys.sim_status, "sim.status", {"op": "status"}, timeout=2.0),
                             20, "sim/status")[0]
            assert not sim.get("paused") and not sim.get("collided"), sim
