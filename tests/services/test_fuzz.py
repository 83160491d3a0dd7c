"""Fuzz every key of the bus (issue 13): the whole default graph runs under the supervisor
(real services in subprocesses, authenticated; usrpwd without the ACL here, so the fuzzer
reaches every handler, as a compromised service of the graph would), and a session puts /
queries malformed variants of every message kind on every key: missing fields, wrong
types, NaN/inf, huge arrays, wrong shapes, not msgpack. Afterwards: 0 crashes, 0 restarts
(the pids and start counts are unchanged, every liveliness token is still there), and the
services still answer and the control loop still runs."""

from __future__ import annotations

import json
import re
import signal
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from shared.osutil import free_port
from shared.wire.codec import encode
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode
from shared.wire.validate import MAX_RISK_POINTS
from tests.graph_helpers import wait_services_alive
from tests.helpers_proc import ROOT, child_env, python_module, start_process, wait_until

KEYS = Keys("r0")
X6 = np.zeros(6)

# key attribute -> (kind, a valid-looking body to mutate, put | get)
TEMPLATES: dict[str, tuple[str, dict[str, Any], str]] = {
    "sim_state": ("sim.state", {"stamp": 3, "seq": 3, "x": X6, "t": 0.1, "t_wall": 1.0}, "put"),
    "sim_state_slow": ("sim.state", {"stamp": 3, "seq": 3, "x": X6, "t": 0.1, "t_wall": 1.0}, "put"),
    "sim_collision": ("sim.collision", {"stamp": 3, "position": [0.0, 0.0, 1.0]}, "put"),
    "sim_observation": ("sim.observation", {"stamp": 3, "pose": {"position": [0, 0, 1], "yaw": 0.0}}, "put"),
    "safety_terms": ("safety.terms", {"stamp": 3, "map_version": 1, "h": 0.5, "row_A": np.zeros(3), "row_b": 0.0,
                                      "psi1": 0.1, "rho_min": 0.2, "compute_ms": 0.1}, "put"),
    "ctrl_cmd": ("ctrl.cmd", {"stamp": 3, "u": np.zeros(3), "status": "ok"}, "put"),
    "ctrl_telemetry": ("ctrl.telemetry", {"stamp": 3, "x": X6, "params_version": 1}, "put"),
    "ctrl_telemetry_slow": ("ctrl.telemetry", {"stamp": 3, "x": X6, "params_version": 1}, "put"),
    "ctrl_goal_status": ("ctrl.goal_status", {"id": "g", "status": "reached"}, "put"),
    "params": ("params", {"version": 99, "params": {"r_v": 0.0}}, "put"),
    "map_version": ("map.version", {"version": 7}, "put"),
    "eig_directions": ("eig.directions", {"stamp": 3, "map_version": 1, "d_pi": [1.0, 0, 0], "d_eta": [0, 1.0, 0],
                                          "grad_norm": 1.0}, "put"),
    "plan_path": ("plan.path", {"goal_id": "g", "plan_version": 1, "points": np.zeros((4, 3))}, "put"),
    "sim_control": ("sim.control", {"op": "bogus"}, "get"),
    "ctrl_goal": ("ctrl.goal", {"op": "set", "id": "g", "position": [0.0, 0.0, 0.6]}, "get"),
    "map_query": ("map.query", {"op": "chunk", "k": 0}, "get"),
    "map_update": ("map.update", {"op": "set_pos_var", "base_version": 1, "pos_var": 1e30}, "get"),
    "safety_risk": ("safety.risk_query", {"points": np.zeros((2, 3))}, "get"),
    "recorder_status": ("recorder.status", {}, "get"),
    "plan_request": ("plan.request", {"goal_id": "g", "goal": [0.0, 0.0, 0.6]}, "get"),
}

BAD_VALUES: list[Any] = ["text", None, [], {}, [1, "a"], float("nan"), float("inf"), -1, 2**63, True,
                         np.full((3,), np.nan), np.zeros((2, 2, 2)), np.zeros((200_000, 3), dtype=np.float32),
                         np.array([1 + 2j, 0, 0])]


def variants(kind: str, body: dict[str, Any]) -> list[bytes]:
    out = [b"\x00not msgpack", b"", encode(kind, {}), encode("ctrl.cmd", {"stamp": 1, "u": [0.0]}),
           encode(kind, {"__nd__": True})]
    for field in body:
        missing = {k: v for k, v in body.items() if k != field}
        out.append(encode(kind, missing))
        for bad in BAD_VALUES:
            out.append(encode(kind, {**body, field: bad}))
    return out


@pytest.fixture
def graph(tmp_path):
    text = (ROOT / "deploy" / "graph.toml").read_text()
    text = text.replace("[zenoh]\n", '[zenoh]\nauth = "usrpwd"   # the fuzzer must reach every handler\n', 1)
    graph_file = tmp_path / "graph.toml"
    graph_file.write_text(text)
    port = free_port()
    log_dir = tmp_path / "logs"
    proc = start_process(python_module("deploy.supervisor", str(graph_file), "--log-dir", str(log_dir),
                                       "--set", f"gateway_port={port}", "--set", "scene=tiny",
                                       "--set", "start=-1.2,0.0,0.6"),
                         tmp_path / "supervisor.out", env=child_env(SPLATPILOT_TOKEN="t"))
    try:
        out = wait_services_alive(proc, log_dir, 120)
        router = re.search(r"router (tcp/[0-9.]+:[0-9]+)", out).group(1)
        yield {"router": router, "log_dir": log_dir}
    finally:
        assert proc.stop(signal.SIGINT, grace=30) == 0


def _services(log_dir: Path) -> dict[str, dict]:
    return json.loads((log_dir / "supervisor.state.json").read_text())["services"]


def test_fuzz_every_key_no_crash_no_restart(graph, monkeypatch):
    monkeypatch.setenv("SPLATPILOT_ZENOH_CREDENTIALS", str(graph["log_dir"] / "zenoh-auth" / "operator.json"))
    before = _services(graph["log_dir"])
    assert all(s["state"] == "alive" and s["starts"] == 1 for s in before.values()), before
    telemetry: list[dict] = []
    with ServiceNode("fuzzer", KEYS, zenoh_config(connect=[graph["router"]])) as node:
        node.subscribe(KEYS.ctrl_telemetry, "ctrl.telemetry", telemetry.append)
        node.watch_alive(lambda *_: None)
        wait_until(lambda: telemetry, 20, "telemetry before the fuzz")
        session = node.session
        sent = 0
        for attr, (kind, body, how) in TEMPLATES.items():
            key = getattr(KEYS, attr)
            for payload in variants(kind, body):
                if how == "put":
                    session.put(key, payload)
                else:
                    for _ in session.get(key, payload=payload, timeout=0.3):
                        pass
                sent += 1
            if how == "put":
                time.sleep(0.05)
        # an oversized risk query is refused, a small one answered
        big = node.get(KEYS.safety_risk, "safety.risk_query", {"points": np.zeros((MAX_RISK_POINTS + 1, 3))},
                       timeout=2.0)
        assert big and big[0]["ok"] is False and str(MAX_RISK_POINTS) in big[0]["error"], big
        small = node.get(KEYS.safety_risk, "safety.risk_query", {"points": np.zeros((2, 3))}, timeout=2.0)
        assert small and small[0]["ok"] is True
        time.sleep(1.0)
        after = _services(graph["log_dir"])
        assert {n: (s["pid"], s["starts"]) for n, s in after.items()} == \
               {n: (s["pid"], s["starts"]) for n, s in before.items()}, (before, after)
        assert all(s["state"] == "alive" for s in after.values()), after
        assert set(before) - {"router"} <= node.alive_services() | {"router"}
        n = len(telemetry)
        wait_until(lambda: len(telemetry) > n + 10, 10, "the control loop still running after the fuzz")
        status = node.get(KEYS.sim_control, "sim.control", {"op": "status"}, timeout=2.0)
        assert status and status[0]["ok"] is not False
        assert node.get(KEYS.recorder_status, "recorder.status", {}, timeout=2.0)
        assert node.get(KEYS.map_query, "map.query", {"op": "summary"}, timeout=2.0)
    assert sent > 500
