"""benchmarks/chaos.py, short (issue 14 item 7, issue 33): 25 s on the tiny scene with a fault
every 2-3 s, one of each kind (kill, stop, disk_full on the log dir's own tmpfs, an impossible
state file); the JSON has the summary fields and every fault with its outcome; no collision, no
lost goal, the supervisor never exits, the simulator refuses the state file."""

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
    p = subprocess.run([sys.executable, "-m", "benchmarks.chaos", "--duration-s", "25", "--scene", "tiny",
                        "--fault-every", "2,3", "--stop-s", "1,2", "--disk-full-s", "2,3", "--disk-mb", "160",
                        "--log-dir", str(tmp_path / "logs"), "--out", str(out)],
                       cwd=ROOT, env=child_env(), capture_output=True, text=True, timeout=420)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    result = json.loads(out.read_text())
    s = result["summary"]
    assert all(f in s for f in FIELDS), s
    assert s["faults_injected"] >= 4 and len(result["faults"]) == s["faults_injected"]
    kinds = ["kill", "stop", "state_file"] + (["disk_full"] if result["config"]["disk_mb"] else [])
    assert all(s["faults_by_kind"][k] >= 1 for k in kinds), (s["faults_by_kind"], result["config"]["disk_why_not"])
    assert s["state_file_unexpected"] == 0, [f for f in result["faults"] if f["kind"] == "state_file"]
    assert not s["supervisor_exited"] and not s["services_failed"], s
    assert s["recovery_unrecovered"] == 0, result["faults"]
    if result["config"]["disk_mb"]:  # the logs outlive the log dir's tmpfs
        assert (tmp_path / "logs.kept" / "supervisor.log").is_file()
    for f in result["faults"]:
        if f["kind"] == "disk_full":
            assert f["free_bytes_after_fill"] < (1 << 20) and f["restarted"], f
            assert "supervisor" in f["degraded_disk"], f  # it says so, and goes on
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


def test_restart_phases_from_the_supervisor_log(tmp_path):
    """benchmarks.chaos.restart_phases: detection -> kill, the backoff and start -> alive per restart,
    from the supervisor's own lines (a stall kill and a crash)."""
    from benchmarks.chaos import restart_phases

    log = tmp_path / "supervisor.log"
    log.write_text("\n".join((
        "2026-12-16 15:29:29,231 WARNING supervisor: safety pid=18424 stalled: no heartbeat for 0.85 s; killing it",
        "2026-12-16 15:29:29,283 WARNING supervisor: safety killed (stalled: no heartbeat for 0.85 s) rc=-9 after 2 s",
        "2026-12-16 15:29:29,283 INFO supervisor: restarting safety in 0.50 s (restart 1/10)",
        "2026-12-16 15:29:29,791 INFO supervisor: started safety pid=19308 (start #2)",
        "2026-12-16 15:29:30,598 INFO supervisor: safety alive after 0.81 s (pid=19308)",
        "2026-12-16 15:31:52,561 WARNING supervisor: planner crashed rc=-9 after 308.5 s",
        "2026-12-16 15:31:52,561 INFO supervisor: started planner pid=20340 (start #3)",
        "2026-12-16 15:31:54,182 INFO supervisor: planner alive after 1.62 s (pid=20340)",
    )) + "\n")
    assert restart_phases(log) == [
        {"service": "safety", "cause": "stall", "kill_s": 0.052, "backoff_s": 0.508, "start_to_alive_s": 0.807},
        {"service": "planner", "cause": "exit", "kill_s": 0.0, "backoff_s": 0.0, "start_to_alive_s": 1.621}]
    assert restart_phases(tmp_path / "missing.log") == []


def test_an_outage_only_the_observer_saw_is_not_a_loop_outage():
    """benchmarks.chaos: the simulator's own counters overrule the observer only when they show
    the loop unbroken across the window (same run, ticking at its rate, no stale or brake tick);
    a stopped simulator, a restarted one, or a single stale or brake tick leaves the observer's verdict."""
    from benchmarks.chaos import Soak, parse_args

    soak = Soak(parse_args(["--log-dir", "/tmp/unused-chaos"]))

    def counters(t: float, ticks: int, stale: int = 0, brake: int = 0, epoch: str = "e1") -> dict:
        return {"t": t, "epoch": epoch, "ticks": ticks, "stale_ticks": stale, "brake_ticks": brake, "rate_hz": 50.0}

    unbroken = {"_sim0": counters(0.0, 1000), "_sim1": counters(10.0, 1500)}
    assert soak._sim_saw_no_outage(unbroken) and unbroken["sim_stale_brake_ticks"] == 0
    for sim1 in (counters(10.0, 1500, stale=1), counters(10.0, 1500, brake=3), counters(10.0, 1100),
                 counters(10.0, 1500, epoch="e2")):
        assert not soak._sim_saw_no_outage({"_sim0": counters(0.0, 1000), "_sim1": sim1}), sim1
    assert not soak._sim_saw_no_outage({"_sim0": None, "_sim1": counters(10.0, 1500)})
    assert not soak._sim_saw_no_outage({"_sim0": counters(0.0, 1000)})  # the second snapshot never came
