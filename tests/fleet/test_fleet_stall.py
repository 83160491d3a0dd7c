"""Stall rules in the fleet (deploy/watchdog.py, the supervisor per host): a SIGSTOPped controller is found by
its host's watchdog within ~1 s, killed and restarted; the other robot is untouched and the
stopped one's goal, resumed by its restarted controller, is reached. 2 robots on 3 hosts:
network namespaces (deploy/netns.sh) where they can be made, else loopback routers."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from deploy.fleet import generate
from deploy.hosts import netns_check
from tests.graph_helpers import fleet_supervisor

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_a_stopped_controller_is_killed_and_restarted_and_its_robot_goes_on(tmp_path: Path) -> None:
    netns = "spw" if netns_check() is None else ""  # namespaces where allowed, else the same on loopback
    g = generate(2, 3, netns=netns)
    with fleet_supervisor(g, tmp_path) as fr:
        t_up = time.monotonic()
        h0 = next(h for h in g["host"] if h["name"] == "h0")
        url = fr.gateway_url()
        assert url
        env = {k: v for k, v in os.environ.items() if not k.startswith("SPLATPILOT_")}
        env["PYTHONPATH"] = str(ROOT)
        time.sleep(max(0.0, t_up + 5.5 - time.monotonic()))  # past the watchdogs' warm-up (5 s from the first
        # heartbeat they heard; after_s is at least 3 s before)
        (x0, y0, _), (x1, y1, _) = g["fleet"]["starts"]
        # r0 0.9 m along the diameter towards the centre (h_s 0.12 m there; at 1.2 m a stone's margin, which
        # the site planner refuses), r1 0.8 m along +x (test_fleet_graph's goal): they stay > 1.5 m apart
        d = ((x1 - x0) ** 2 + (y1 - y0) ** 2) ** 0.5
        goals = {"r0": (x0 + 0.9 * (x1 - x0) / d, y0 + 0.9 * (y1 - y0) / d, 1.0), "r1": (x1 + 0.8, y1, 1.0)}
        cli = []
        for rid, (x, y, z) in goals.items():
            cmd = [sys.executable, "-m", "services.cli", "goal", f"{x:.4f}", f"{y:.4f}", str(z), "--robot", rid,
                   "--tolerance", "0.25", "--wait", "--timeout", "150", "--url", url, "--token", fr.token]
            cli.append(subprocess.Popen((["ip", "netns", "exec", h0["netns"]] if netns else []) + cmd, cwd=ROOT,
                                        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True))
        goal_file = fr.log_dir / "r0.controller" / "goal.json"
        deadline = time.monotonic() + 120  # a fresh checkout's first fleet start compiles numba kernels cold
        while not (goal_file.exists() and json.loads(goal_file.read_text()).get("status") == "active"):
            if time.monotonic() >= deadline:  # say what the goal command printed (it failed once in CI, cause unseen)
                for p in cli:
                    p.kill()
                outs = [p.communicate(timeout=10)[0] for p in cli]
                raise AssertionError(f"r0's goal never became active; the goal commands printed: {outs}")
            time.sleep(0.1)  # polling the controller's goal file
        time.sleep(0.5)  # under way
        pid = fr.pids()["r0.controller"]
        t_stop = time.monotonic()
        os.kill(pid, signal.SIGSTOP)
        deadline = t_stop + 10
        while not fr.stalls:
            assert time.monotonic() < deadline, "the stopped controller was not found"
            time.sleep(0.05)  # polling the supervisor's record of the watchdogs' verdicts
        stall = fr.stalls[0]
        assert stall["service"] == "r0.controller" and stall["pid"] == pid, fr.stalls
        m = re.match(r"no heartbeat for ([0-9.]+) s", stall["reason"])
        assert m and float(m.group(1)) <= 1.2, stall  # after_s 0.8 + one heartbeat (+ a tick)
        assert stall["at"] - t_stop <= 1.5, (stall["at"] - t_stop, stall)  # found and killed within ~1 s
        host = next(s["host"] for s in g["service"] if s["name"] == "r0.controller")
        assert f"watchdog: stalled r0.controller pid={pid}: no heartbeat" in (
            fr.log_dir / f"{host}.watchdog.log").read_text()
        ctrl_log = fr.log_dir / "r0.controller.log"
        deadline = time.monotonic() + 90
        while "resuming goal" not in ctrl_log.read_text(errors="replace"):  # (logged just after "ready")
            assert time.monotonic() < deadline, "r0's controller killed but not back with its goal"
            time.sleep(0.2)  # polling its log
        log = ctrl_log.read_text(errors="replace")
        assert log.count("controller: ready") == 2
        assert f"supervisor: r0.controller pid={pid} stalled: no heartbeat" in log
        outs = []
        for p in cli:
            out, _ = p.communicate(timeout=200)
            outs.append(out)
        assert cli[0].returncode == 0 and "of r0: reached" in outs[0], outs[0]
        assert cli[1].returncode == 0 and "of r1: reached" in outs[1], outs[1]
        assert fr.restarts() == {"r0.controller": 1}, fr.restarts()  # r1 (and everything else) untouched
        assert [s["service"] for s in fr.stalls] == ["r0.controller"], fr.stalls
