"""benchmarks/chaos.py, short (issue 14 item 7): 60 s on the tiny scene with a fault every 8-12 s;
the JSON has the summary fields and every fault with its outcome; no collision, no lost goal."""

import json
import subprocess
import sys

import pytest

from tests.helpers_proc import ROOT, child_env

FIELDS = ("duration_s", "faults_injected", "collisions", "goals_completed", "lost_goals", "recovery_s_p50",
          "recovery_s_p99", "memory_growth_pct", "missed_ticks")


@pytest.mark.slow
def test_chaos_short(tmp_path):
    out = tmp_path / "chaos.json"
    p = subprocess.run([sys.executable, "-m", "benchmarks.chaos", "--duration-s", "60", "--scene", "tiny",
                        "--fault-every", "8,12", "--log-dir", str(tmp_path / "logs"), "--out", str(out)],
                       cwd=ROOT, env=child_env(), capture_output=True, text=True, timeout=420)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    result = json.loads(out.read_text())
    s = result["summary"]
    assert all(f in s for f in FIELDS), s
    assert s["faults_injected"] >= 3 and len(result["faults"]) == s["faults_injected"]
    assert all({"service", "kind", "t_s", "recovery_s", "restarted"} <= set(f) for f in result["faults"])
    assert s["collisions"] == 0, result["collisions"]
    assert s["lost_goals"] == 0, result["goals"]
    assert s["goals_completed"] >= 1


def test_recovery_counts_only_faults_that_interrupt_the_loop():
    """benchmarks.chaos recovery: a fault that never stops the loop has recovery 0 (a SIGSTOP of a
    service off the loop does not count its stop time); a kill that makes the controller brake
    recovers at the first of 10 non-brake commands after the brakes, measured from the fault (a
    command sent before the loop noticed does not count); a silence in ctrl.cmd is an interruption."""
    from benchmarks.chaos import Soak, parse_args

    soak = Soak(parse_args(["--log-dir", "/tmp/unused-chaos"]))
    soak.t_obs_end = 100.0
    dt = 0.02

    def stream(t0: float, t1: float, status: str = "ok") -> list[tuple[float, str]]:
        return [(t0 + i * dt, status) for i in range(int(round((t1 - t0) / dt)))]

    # a 3 s SIGSTOP of the recorder: commands never stop
    soak.cmds = stream(0.0, 60.0)
    r = soak._recovery({"_t_fault": 2.0, "_t_end": 5.0}, 50.0)
    assert r == {"interrupted": False, "recovery_s": 0.0}
    # safety killed at 2.0: two more ok commands, brakes from 2.1 to 3.3, one lone ok, brakes, ok from 3.5
    soak.cmds = stream(0.0, 2.06) + stream(2.06, 3.3, "brake_no_safety") + [(3.3, "ok")] + \
        stream(3.32, 3.5, "brake_no_safety") + stream(3.5, 60.0)
    r = soak._recovery({"_t_fault": 2.0, "_t_end": 2.0}, 50.0)
    assert r["interrupted"] and abs(r["recovery_s"] - 1.5) < 1e-6, r
    # the controller killed at 2.0: no commands for 1.2 s
    soak.cmds = stream(0.0, 2.0) + stream(3.2, 60.0)
    r = soak._recovery({"_t_fault": 2.0, "_t_end": 2.0}, 50.0)
    assert r["interrupted"] and abs(r["recovery_s"] - 1.2) < 1e-6, r
    # never recovered before the next fault
    soak.cmds = stream(0.0, 2.0) + stream(2.0, 10.0, "brake_no_safety")
    assert soak._recovery({"_t_fault": 2.0, "_t_end": 2.0}, 8.0) == {"interrupted": True, "recovery_s": None}
