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
