"""Faults on the whole graph (deploy/graph.toml under the supervisor, tiny scene, the bus under
the generated ACL): issue 14.

- a SIGSTOPped safety service is a stall: the supervisor kills and restarts it within ~1 s
  (measured from the SIGSTOP to its "stalled" line and to the new process);
- meanwhile the robot brakes: on the recorded sim.state, every run of braking states has a
  non-increasing speed, decelerating at most a_max;
- a controller killed with SIGKILL mid-goal: the restarted one resumes the goal (goal.json) and
  it is reached; while no controller runs, the gateway does not show it active;
- a simulator killed with SIGKILL mid-goal resumes where the robot was (no teleport);
- a gateway killed with SIGKILL mid-goal: the restarted one knows the goal (position, tolerance)
  and shows it reached; a finished goal survives another kill (its goal table on disk);
- a configuration error (unknown scene) is not restarted: the supervisor prints the cause and
  exits 78 within seconds.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
import urllib.request
from datetime import datetime
from pathlib import Path

import numpy as np
import pytest

from shared.osutil import free_port
from shared.params import Params
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode
from tests.graph_helpers import wait_services_alive
from tests.helpers_proc import ROOT, child_env, python_module, start_process, wait_until

TOKEN = "test-token"
START = "-1.2,0.0,0.6"
GOALS = ([1.2, 1.2, 0.6], [-1.2, -1.2, 0.6], [1.2, -1.2, 0.6])  # around the tiny scene's patch
pytestmark = pytest.mark.slow


def http(method: str, url: str, body: dict | None = None) -> dict:
    req = urllib.request.Request(url, data=None if body is None else json.dumps(body).encode(), method=method,
                                 headers={"Authorization": f"Bearer {TOKEN}", "Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=25) as r:
        return json.loads(r.read())  # type: ignore[no-any-return]


def sup_state(log_dir: Path) -> dict:
    return json.loads((log_dir / "supervisor.state.json").read_text())  # type: ignore[no-any-return]


def log_time(line: str) -> float:
    """The wall-clock time of a supervisor.log line ("2024-01-02 03:04:05,678 ...")."""
    stamp = re.match(r"(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3})", line)
    assert stamp, line
    return datetime.strptime(stamp.group(1), "%Y-%m-%d %H:%M:%S,%f").timestamp()


def wait_line(log_dir: Path, pattern: str, timeout: float) -> str:
    def find() -> str | None:
        for line in (log_dir / "supervisor.log").read_text(errors="replace").splitlines():
            if re.search(pattern, line):
                return line
        return None
    return wait_until(find, timeout, f"{pattern!r} in supervisor.log", interval=0.02)


def speed(s: dict) -> float:
    return float(np.linalg.norm(np.asarray(s["x"])[3:6]))


def braking_runs(states: list[dict]) -> list[list[dict]]:
    """Maximal runs of consecutive (same epoch, seq + 1) braking, unpaused states."""
    runs: list[list[dict]] = []
    cur: list[dict] = []
    for s in states:
        if s.get("braking") and not s.get("paused"):
            if cur and (s["epoch"] != cur[-1]["epoch"] or s["seq"] != cur[-1]["seq"] + 1):
                runs.append(cur)
                cur = []
            cur.append(s)
        elif cur:
            runs.append(cur)
            cur = []
    if cur:
        runs.append(cur)
    return runs


def assert_monotone_braking(states: list[dict], a_max: float, dt: float) -> int:
    """Every braking run: speed non-increasing, |dv| <= a_max dt. Returns the states checked."""
    n = 0
    for run in braking_runs(states):
        for a, b in zip(run, run[1:], strict=False):
            va, vb = np.asarray(a["x"])[3:6], np.asarray(b["x"])[3:6]
            assert speed(b) <= speed(a) + 1e-9, f"speed rose while braking: {speed(a):.4f} -> {speed(b):.4f} " \
                                                 f"(seq {a['seq']} -> {b['seq']})"
            assert float(np.linalg.norm(vb - va)) <= a_max * dt * (1 + 1e-6) + 1e-9, "deceleration above a_max"
            n += 1
    return n


@pytest.fixture(scope="module")
def graph(tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    tmp = tmp_path_factory.mktemp("faults")
    port = free_port()
    log_dir = tmp / "logs"
    proc = start_process(python_module("deploy.supervisor", str(ROOT / "deploy" / "graph.toml"), "--log-dir",
                                       str(log_dir), "--set", f"gateway_port={port}", "--set", "scene=tiny",
                                       "--set", f"start={START}", "--set", "model=double_integrator"),
                         tmp / "supervisor.out", env=child_env(SPLATPILOT_TOKEN=TOKEN))
    try:
        out = wait_services_alive(proc, log_dir, 180)
        router = re.search(r"router (tcp/[0-9.]+:[0-9]+)", out).group(1)  # type: ignore[union-attr]
        yield {"base": f"http://127.0.0.1:{port}", "router": router, "log_dir": log_dir, "proc": proc,
               "t_alive": time.monotonic()}
    finally:
        assert proc.stop(signal.SIGINT, grace=30) == 0


def test_stall_brake_resume_and_no_teleport(graph, monkeypatch):  # type: ignore[no-untyped-def]
    base, log_dir = graph["base"], graph["log_dir"]
    states: list[dict] = []
    collisions: list[dict] = []
    monkeypatch.setenv("SPLATPILOT_ZENOH_CREDENTIALS", str(log_dir / "zenoh-auth" / "operator.json"))
    prm = Params()
    dt = 1.0 / 50
    with ServiceNode("test", Keys("r0"), zenoh_config(connect=[graph["router"]])) as node:
        node.subscribe(node.keys.sim_state, "sim.state", states.append)
        node.subscribe(node.keys.sim_collision, "sim.collision", collisions.append)
        wait_until(lambda: len(states) > 10, 20, "states")

        # --- 1. a goal; while the robot moves, SIGSTOP the safety service
        g1 = http("POST", f"{base}/goals", {"position": GOALS[0], "tolerance": 0.2})["id"]
        wait_until(lambda: speed(states[-1]) > 0.15, 30, "the robot under way")
        # past the supervisor's warm-up (WARMUP_AFTER_S while a service is alive < warmup_s)
        wait_until(lambda: time.monotonic() - graph["t_alive"] > 6.0, 10, "the warm-up over", interval=0.1)
        pid = sup_state(log_dir)["services"]["safety"]["pid"]
        t_stop = time.time()
        os.kill(pid, signal.SIGSTOP)
        line = wait_line(log_dir, rf"safety pid={pid} stalled", 10)
        detected = log_time(line) - t_stop
        wait_until(lambda: sup_state(log_dir)["services"]["safety"]["pid"] not in (pid, None), 10, "safety restarted")
        restarted = time.time() - t_stop
        print(f"safety SIGSTOP: stall detected after {detected:.3f} s, new process after {restarted:.3f} s")
        assert detected <= 1.0, line
        assert restarted <= 2.5
        status = wait_until(lambda: (s := http("GET", f"{base}/goals/{g1}")["status"]) not in
                            ("planning", "active", "unknown") and s, 120, "goal 1 finished")
        assert status == "reached", http("GET", f"{base}/goals/{g1}")
        n = assert_monotone_braking(list(states), prm.a_max, dt)
        print(f"braking states checked: {n}")
        assert n >= 5

        # --- 2. kill -9 the controller mid-goal: the goal is resumed and reached
        g2 = http("POST", f"{base}/goals", {"position": GOALS[1], "tolerance": 0.2})["id"]
        wait_until(lambda: speed(states[-1]) > 0.15, 30, "the robot under way (goal 2)")
        cpid = sup_state(log_dir)["services"]["controller"]["pid"]
        t_kill = time.monotonic()
        os.kill(cpid, signal.SIGKILL)
        shown: list[tuple[float, str, bool]] = []  # (s after the kill, status shown, a controller alive)

        def finished() -> str | None:
            rec = http("GET", f"{base}/goals/{g2}")
            svc = sup_state(log_dir)["services"]["controller"]
            shown.append((time.monotonic() - t_kill, rec["status"], svc["pid"] != cpid and svc["state"] == "alive"))
            return rec["status"] if rec["status"] not in ("planning", "active", "unknown") else None

        status = wait_until(finished, 120, "goal 2 finished", interval=0.2)
        rec = http("GET", f"{base}/goals/{g2}")
        assert status == "reached", (rec, shown)
        assert rec["position"] == pytest.approx(GOALS[1]) and rec["tolerance"] == pytest.approx(0.2)
        dead_active = [s for s in shown if s[0] > 3.5 and not s[2] and s[1] == "active"]
        assert not dead_active, shown
        assert any(s[1] == "unknown" for s in shown) or all(s[2] for s in shown if s[0] > 3.5), shown
        assert "resuming goal " + g2 in (log_dir / "controller.log").read_text()

        # --- 3. kill -9 the simulator mid-goal: the robot resumes where it was
        http("POST", f"{base}/goals", {"position": GOALS[2], "tolerance": 0.2})
        wait_until(lambda: speed(states[-1]) > 0.15, 30, "the robot under way (goal 3)")
        spid = sup_state(log_dir)["services"]["simulator"]["pid"]
        old_epoch = states[-1]["epoch"]
        os.kill(spid, signal.SIGKILL)
        first_new = wait_until(lambda: next((s for s in list(states) if s["epoch"] != old_epoch), None), 60,
                               "a state of the restarted simulator")
        last_old = [s for s in list(states) if s["epoch"] == old_epoch][-1]
        jump = float(np.linalg.norm(np.asarray(first_new["position"]) - np.asarray(last_old["position"])))
        print(f"simulator restart: position jump {jump:.4f} m")
        assert jump <= 0.02, (last_old["position"], first_new["position"])
        assert not collisions


def test_stopping_services_off_the_loop_never_stalls_it(graph, monkeypatch):  # type: ignore[no-untyped-def]
    """SIGSTOP every service off the control loop at once (gateway, recorder, eig, planner: each a
    subscriber of the loop's keys) for 3 s mid-goal: their queues fill, but every publisher puts
    with congestion control Drop, so the loop (simulator -> safety -> controller) keeps answering
    each state: no ctrl.cmd silence anywhere near the stop (a blocked publisher would show one of
    ~3 s; the bound, 1 s, is a stall's, far above the 20 ms period), nobody is restarted for it,
    and the goal is reached. The graph runs those services niced, the loop's own not."""
    base, log_dir = graph["base"], graph["log_dir"]
    cmds: list[float] = []
    states: list[dict] = []
    monkeypatch.setenv("SPLATPILOT_ZENOH_CREDENTIALS", str(log_dir / "zenoh-auth" / "operator.json"))
    services = sup_state(log_dir)["services"]
    off_loop = ("gateway", "recorder", "eig", "planner")

    def nice(pid: int) -> int:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[16])

    assert all(nice(services[n]["pid"]) > nice(services["safety"]["pid"]) for n in off_loop)
    assert nice(services["simulator"]["pid"]) == nice(services["controller"]["pid"]) == nice(services["safety"]["pid"])
    with ServiceNode("test", Keys("r0"), zenoh_config(connect=[graph["router"]])) as node:
        node.subscribe(node.keys.ctrl_cmd, "ctrl.cmd", lambda _b: cmds.append(time.monotonic()))
        node.subscribe(node.keys.sim_state, "sim.state", states.append)
        wait_until(lambda: len(states) > 10, 20, "states")
        here = np.asarray(states[-1]["x"])[:3]
        goal = max(GOALS, key=lambda g: float(np.linalg.norm(np.asarray(g) - here)))
        gid = http("POST", f"{base}/goals", {"position": goal, "tolerance": 0.25})["id"]
        wait_until(lambda: speed(states[-1]) > 0.15, 30, "the robot under way")
        pids = {n: sup_state(log_dir)["services"][n]["pid"] for n in off_loop}
        t0 = time.monotonic()
        for pid in pids.values():
            os.kill(pid, signal.SIGSTOP)
        try:
            time.sleep(3.0)
        finally:
            for pid in pids.values():
                os.kill(pid, signal.SIGCONT)
        t1 = time.monotonic()
        time.sleep(2.0)  # the backlog they had is delivered now
        window = [t for t in list(cmds) if t0 - 0.5 <= t <= t1 + 2.0]
        gaps = np.diff(window)
        print(f"off-loop SIGSTOP 3 s: {len(window)} commands, longest gap {gaps.max():.3f} s")
        assert len(window) > 50 and gaps.max() < 1.0, gaps.max()
        status = wait_until(lambda: (s := http("GET", f"{base}/goals/{gid}")["status"]) not in
                            ("planning", "active", "unknown", "pending") and s, 120, "the goal finished")
        assert status == "reached", http("GET", f"{base}/goals/{gid}")
        assert {n: sup_state(log_dir)["services"][n]["pid"] for n in off_loop} == pids  # none restarted


def test_gateway_kill_keeps_the_goal(graph, monkeypatch):  # type: ignore[no-untyped-def]
    """kill -9 of the gateway mid-goal (the supervisor restarts it): the goal is still known with
    its position and tolerance and reaches "reached"; after another kill -9 the finished goal is
    still there (the goal table in <log-dir>/gateway.goals.json), not 404."""
    base, log_dir = graph["base"], graph["log_dir"]
    states: list[dict] = []
    monkeypatch.setenv("SPLATPILOT_ZENOH_CREDENTIALS", str(log_dir / "zenoh-auth" / "operator.json"))

    def kill_gateway() -> None:
        gpid = sup_state(log_dir)["services"]["gateway"]["pid"]
        os.kill(gpid, signal.SIGKILL)
        wait_until(lambda: (s := sup_state(log_dir)["services"]["gateway"])["pid"] not in (gpid, None)
                   and s["state"] == "alive", 60, "the gateway restarted")

        def up() -> bool:
            try:
                http("GET", f"{base}/health")
                return True
            except OSError:
                return False
        wait_until(up, 30, "the new gateway's /health", interval=0.2)

    with ServiceNode("test", Keys("r0"), zenoh_config(connect=[graph["router"]])) as node:
        node.subscribe(node.keys.sim_state, "sim.state", states.append)
        wait_until(lambda: len(states) > 10, 20, "states")
        here = np.asarray(states[-1]["x"])[:3]
        goal = max(GOALS, key=lambda g: float(np.linalg.norm(np.asarray(g) - here)))
        gid = http("POST", f"{base}/goals", {"position": goal, "tolerance": 0.25})["id"]
        wait_until(lambda: speed(states[-1]) > 0.15, 30, "the robot under way")
        kill_gateway()
        rec = http("GET", f"{base}/goals/{gid}")  # at once: from the persisted table
        assert rec["position"] == pytest.approx(goal) and rec["tolerance"] == pytest.approx(0.25), rec
        status = wait_until(lambda: (s := http("GET", f"{base}/goals/{gid}")["status"]) not in
                            ("planning", "active", "unknown", "pending") and s, 120, "the goal finished")
        assert status == "reached", http("GET", f"{base}/goals/{gid}")
        time.sleep(0.5)  # the table is written within 0.2 s of a change
        kill_gateway()
        rec = http("GET", f"{base}/goals/{gid}")
        assert rec["status"] == "reached" and rec["position"] == pytest.approx(goal), rec
        assert rec["tolerance"] == pytest.approx(0.25), rec


def test_config_error_is_not_restarted_and_shown(tmp_path):  # type: ignore[no-untyped-def]
    log_dir = tmp_path / "logs"
    t0 = time.monotonic()
    p = subprocess.run([sys.executable, "-m", "deploy.supervisor", str(ROOT / "deploy" / "graph.toml"), "--log-dir",
                        str(log_dir), "--set", "scene=nosuchscene", "--set", "gateway_port=0"],
                       cwd=ROOT, env=child_env(SPLATPILOT_TOKEN=TOKEN), capture_output=True, text=True, timeout=120)
    took = time.monotonic() - t0
    print(f"config error: supervisor exited {p.returncode} after {took:.2f} s")
    assert p.returncode == 78, p.stderr[-3000:]
    assert "configuration error" in p.stderr and "unknown scene" in p.stderr, p.stderr[-3000:]
    assert "restarting map_store" not in p.stderr and "restarting simulator" not in p.stderr
    line = next(ln for ln in (log_dir / "supervisor.log").read_text().splitlines() if "configuration error" in ln)
    first = (log_dir / "supervisor.log").read_text().splitlines()[0]
    shown_after = log_time(line) - log_time(first)
    print(f"config error shown {shown_after:.2f} s after the supervisor started")
    assert shown_after <= 5.0
