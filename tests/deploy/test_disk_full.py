"""Disk faults and secrets of the log dir (issue 33 items 2 and 5), on the real graph (tiny scene)
under the real supervisor, its --log-dir on a small tmpfs of its own:

- started without $SPLATPILOT_TOKEN, the generated gateway token is in <log_dir>/gateway.token (0600)
  and in no other file (no log); the log dir is 0700;
- the tmpfs filled during a goal (and a service killed, so that the supervisor must write its state
  and the service's log header): the supervisor says "degraded" once on stderr and in its heartbeat,
  stops nothing, restarts the service; the goal is reached, 0 collisions.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import stat
import subprocess
import time
import urllib.request
from pathlib import Path
from typing import Any

import pytest

from shared.osutil import free_port
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode
from tests.graph_helpers import wait_services_alive
from tests.helpers_proc import ROOT, child_env, python_module, start_process, wait_until

START = "-1.2,0.0,0.6"
GOAL = [-0.85, 0.85, 0.6]  # along the tiny scene's free start circle (tests/deploy/test_graph.py)

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def tmpfs(tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    mnt = tmp_path_factory.mktemp("tmpfs")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=48m", "tmpfs", str(mnt)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


@pytest.fixture(scope="module")
def graph(tmpfs: Path, tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    out = tmp_path_factory.mktemp("disk") / "supervisor.out"  # the supervisor's stdout/stderr: elsewhere
    port = free_port()
    log_dir = tmpfs / "logs"
    proc = start_process(python_module("deploy.supervisor", str(ROOT / "deploy" / "graph.toml"), "--log-dir",
                                       str(log_dir), "--set", f"gateway_port={port}", "--set", "scene=tiny",
                                       "--set", f"start={START}", "--set", "model=double_integrator"),
                         out, env=child_env())  # no SPLATPILOT_TOKEN: the supervisor makes one
    try:
        text = wait_services_alive(proc, log_dir, 180)  # (its report reads the tmpfs logs before teardown)
        router = re.search(r"router (tcp/[0-9.]+:[0-9]+)", text).group(1)  # type: ignore[union-attr]
        yield {"base": f"http://127.0.0.1:{port}", "router": router, "log_dir": log_dir, "proc": proc, "out": out}
    finally:
        proc.stop(signal.SIGINT, grace=30)


def http(method: str, url: str, token: str, body: Any = None) -> Any:
    req = urllib.request.Request(url, method=method, data=None if body is None else json.dumps(body).encode(),
                                 headers={"Authorization": f"Bearer {token}", "Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=30) as r:
        return json.loads(r.read())


def test_generated_token_only_in_its_0600_file_and_the_log_dir_is_0700(graph) -> None:  # type: ignore[no-untyped-def]
    log_dir: Path = graph["log_dir"]
    assert stat.S_IMODE(log_dir.stat().st_mode) == 0o700
    path = log_dir / "gateway.token"
    assert path.is_file(), sorted(p.name for p in log_dir.iterdir())
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    token = path.read_text().strip()
    assert len(token) >= 16
    http("GET", f"{graph['base']}/goals", token)  # the gateway's token indeed
    time.sleep(1.0)  # the services' start-up logs written
    leaks = [str(p) for p in [*log_dir.rglob("*"), graph["out"]]
             if p.is_file() and p != path and token.encode() in p.read_bytes()]
    assert not leaks, leaks


def token_of(log_dir: Path) -> str:
    """The gateway's token: its file (or, as before issue 33, the line the gateway logged)."""
    if (log_dir / "gateway.token").is_file():
        return (log_dir / "gateway.token").read_text().strip()
    return (log_dir / "gateway.log").read_text().split("generated token:")[1].split()[0]


def fill(directory: Path) -> int:
    """Write zeros into directory/fill until the disk is full; the bytes written."""
    n = 0
    with open(directory / "fill", "wb", buffering=0) as f, contextlib.suppress(OSError):
        while True:
            n += f.write(b"\0" * (1 << 20))
    with contextlib.suppress(OSError), open(directory / "fill2", "wb", buffering=0) as f:  # the last pages
        while True:
            n += f.write(b"\0" * 4096)
    return n


def test_a_full_log_disk_during_a_goal_stops_nothing(graph, tmpfs, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    log_dir: Path = graph["log_dir"]
    token = token_of(log_dir)
    monkeypatch.setenv("SPLATPILOT_ZENOH_CREDENTIALS", str(log_dir / "zenoh-auth" / "operator.json"))
    collisions: list[dict] = []
    health: dict[str, dict] = {}
    state_before = json.loads((log_dir / "supervisor.state.json").read_text())
    with ServiceNode("test", Keys("r0"), zenoh_config(connect=[graph["router"]])) as node:
        node.subscribe(node.keys.sim_collision, "sim.collision", collisions.append)
        node.watch_health(lambda b: health.__setitem__(str(b.get("service")), b))
        wait_until(lambda: "supervisor" in health and "eig" in health, 20, "heartbeats")
        gid = http("POST", f"{graph['base']}/goals", token, {"position": GOAL, "tolerance": 0.2})["id"]
        assert fill(tmpfs) > 0
        assert os.statvfs(tmpfs).f_bavail * os.statvfs(tmpfs).f_frsize < (1 << 20)
        # a service killed: the supervisor must write its state and the service's log header now
        eig_pid = state_before["services"]["eig"]["pid"]
        os.kill(eig_pid, signal.SIGKILL)
        wait_until(lambda: (health.get("supervisor", {}).get("degraded") or {}).get("disk"), 20,
                   "the supervisor's heartbeat says degraded: disk")
        wait_until(lambda: health["eig"].get("pid") not in (None, eig_pid), 60, "eig restarted")
        status = wait_until(lambda: (s := http("GET", f"{graph['base']}/goals/{gid}", token)["status"])
                            not in ("pending", "active") and s, 120, "the goal to finish")
        assert status == "reached", http("GET", f"{graph['base']}/goals/{gid}", token)
        assert not collisions
        assert graph["proc"].popen.poll() is None, "the supervisor exited"
        for name, svc in state_before["services"].items():  # every other process still the same one
            if name != "eig" and svc["pid"]:
                os.kill(svc["pid"], 0)
    assert graph["out"].read_text().count("supervisor: degraded:") == 1
    json.loads((log_dir / "supervisor.state.json").read_text())  # the last whole state, never a torn one
