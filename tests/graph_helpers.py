"""The whole graph under the supervisor, for tests that drive it over HTTP (tests/deploy,
tests/services/test_planner_service.py), and a generated fleet graph under the supervisor in this
process (tests/fleet).

    with running_graph(tmp_path, "scene=tiny", f"start={START}") as g:   # {port, base, router, log_dir, proc}
        code, body = http("POST", f"{g['base']}/goals", {"position": [...]})
    with fleet_supervisor(generate(2, 1), tmp_path) as sup:            # deploy.supervisor.Supervisor
        sup.gateway_url(), sup.pids(), sup.restarts(), sup.stalls, sup.cut("h1"), ...
"""

from __future__ import annotations

import contextlib
import json
import re
import signal
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from deploy.fleet import to_toml
from deploy.graph import load_graph
from deploy.supervisor import Supervisor
from shared.osutil import free_port
from tests.helpers_proc import ROOT, Proc, child_env, python_module, start_process

TOKEN = "test-token"


def http(method: str, url: str, body: Any = None, timeout: float = 30.0) -> tuple[int, Any]:
    """(status, JSON body) of one request with the test token; HTTP errors are returned, not raised."""
    req = urllib.request.Request(url, data=None if body is None else json.dumps(body).encode(), method=method,
                                 headers={"Authorization": f"Bearer {TOKEN}", "Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


@contextlib.contextmanager
def running_graph(tmp_path: Path, *sets: str, alive_timeout: float = 180.0,
                  only: str | None = None) -> Iterator[dict[str, Any]]:
    """deploy/graph.toml under the supervisor on a free gateway port, with `--set` for each of
    `sets` (and `--only` when given); stopped with SIGINT (and its exit status checked) at the end."""
    port = free_port()
    log_dir = tmp_path / "logs"
    args = [str(ROOT / "deploy" / "graph.toml"), "--log-dir", str(log_dir), "--set", f"gateway_port={port}"]
    if only:
        args += ["--only", only]
    for s in sets:
        args += ["--set", s]
    proc = start_process(python_module("deploy.supervisor", *args), tmp_path / "supervisor.out",
                         env=child_env(SPLATPILOT_TOKEN=TOKEN))
    try:
        out = wait_services_alive(proc, log_dir, alive_timeout)
        found = re.search(r"router (tcp/[0-9.]+:[0-9]+)", out)
        assert found, out[-2000:]
        yield {"port": port, "base": f"http://127.0.0.1:{port}", "router": found.group(1), "log_dir": log_dir,
               "proc": proc}
    finally:
        assert proc.stop(signal.SIGINT, grace=30) == 0


def wait_services_alive(proc: Proc, log_dir: Path, timeout: float) -> str:
    """The supervisor's output once it says "services alive"; on a timeout the error carries
    `startup_report`, so that a slow or stuck start can be read from CI's output alone."""
    try:
        return proc.wait_for_log("services alive", timeout=timeout)
    except AssertionError as e:
        raise AssertionError(f"{e}\n{startup_report(proc.log(), log_dir)}") from None


def startup_report(supervisor_out: str, log_dir: Path, lines: int = 25) -> str:
    """The supervisor's own lines, the services it never saw alive, and the tail of each one's log: what a
    timeout in a graph's start needs to be read from CI's output alone."""
    started = set(re.findall(r"started (\w+) pid=", supervisor_out))
    alive = set(re.findall(r"supervisor: (\w+) alive after", supervisor_out))
    parts = ["--- supervisor.out (tail)", *supervisor_out.splitlines()[-40:],
             f"--- never alive: {sorted(started - alive) or 'none'}"]
    for name in sorted(started - alive):
        path = log_dir / f"{name}.log"
        text = path.read_text(errors="replace") if path.is_file() else "(no log)"
        parts += [f"--- {path.name} (tail)", *text.splitlines()[-lines:]]
    return "\n".join(parts)


def fleet_supervisor(graph: dict[str, Any], tmp_path: Path) -> Supervisor:
    """A generated fleet graph (deploy.fleet.generate) written to tmp_path/fleet.toml and loaded as the
    supervisor loads it, its logs in tmp_path/logs: `with fleet_supervisor(g, tmp_path) as sup:` runs it."""
    path = tmp_path / "fleet.toml"
    path.write_text(to_toml(graph))
    log_dir = tmp_path / "logs"
    return Supervisor(load_graph(path, log_dir), log_dir)
