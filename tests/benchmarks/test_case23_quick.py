"""benchmarks.case23 --quick runs end to end and writes sane rows (narrow_gap, proxy directions)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

from tests.helpers_proc import ROOT, child_env


def test_case23_quick(tmp_path: Path) -> None:
    out = tmp_path / "docs"
    subprocess.run([sys.executable, "-m", "benchmarks.case23", "--quick", "--out-dir", str(out), "--no-plots",
                    "--max-steps", "160"], cwd=ROOT, env=child_env(), check=True, timeout=170)
    doc = json.loads((out / "results" / "case23_quick.json").read_text())
    assert doc["machine"] and doc["commit"]
    rows = {r["experiment"]: r for r in doc["rows"]}
    assert set(rows) == {"caseII_q2", "off", "hard"}
    for r in rows.values():
        assert r["scene"] == "narrow_gap" and r["q"] in (1, 2)
        assert isinstance(r["reached"], bool) and r["collisions"] >= 0 and r["infeasible_qp"] >= 0
        assert math.isfinite(r["min_h_s"]) and 0.0 <= r["uncertainty_reduction"] <= 1.0 and r["eig_acquired"] >= 0
        assert (r["time_to_goal_s"] is None) == (not r["reached"])
        # the gap starts closed (h_s < 0 under the initial uncertainty) and looking opens it
        assert r["h_s_probe_initial"] < 0 < r["h_s_probe_final"]
        assert r["collisions"] == 0
    assert rows["off"]["perception"] == "off" and rows["hard"]["perception"] == "hard"
    assert rows["off"]["reached"] and rows["off"]["uncertainty_reduction"] > 0.1
    series = json.loads((out / "case23" / "narrow_gap_series_quick.json").read_text())
    assert len(series["off"]["h_s"]) == rows["off"]["steps"]
