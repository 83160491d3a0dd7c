"""benchmarks.case23 --quick runs end to end and writes sane rows (narrow_gap, proxy directions)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

from tests.helpers_proc import ROOT, child_env


def test_case23_quick(tmp_path: Path) -> None:
    out = tmp_path / "case23"
    subprocess.run([sys.executable, "-m", "benchmarks.case23", "--quick", "--out-dir", str(out), "--no-plots",
                    "--max-steps", "160"], cwd=ROOT, env=child_env(), check=True, timeout=170)
    doc = json.loads((out / "quick" / "latest.json").read_text())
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
    series = json.loads((out / "series" / "narrow_gap_series_quick.json").read_text())
    assert len(series["off"]["h_s"]) == rows["off"]["steps"]


def test_case23_merge_keeps_every_part(tmp_path: Path) -> None:
    """--merge joins per-scene runs: every row, each part's commit and load, the planned-rows table."""
    from benchmarks.case23 import merge

    row = {"experiment": "drone_off_look", "scene": "side_gap", "q": 2, "w_pi": 0.01, "perception": "off",
           "reached": True, "collisions": 0, "min_h_s": 0.05, "infeasible_qp": 0, "uncertainty_reduction": 0.6,
           "eig_acquired": 1.0, "time_to_goal_s": 11.2, "h_s_probe_initial": -0.005, "h_s_probe_final": 0.15,
           "model": "drone", "backend": None, "t_goal_s": 11.2, "task_unc_reduction": 0.6, "slack_active_frac": 0.0,
           "planned": True, "look": True, "look_gave_up": False, "opened_t_s": 2.0, "route": "short",
           "path_length_m": 5.1, "task_unc_reduction_obstacles": 0.8, "decisive_unc_reduction": 0.9,
           "path_unc_reduction": 0.6}
    for i, scene in enumerate(("side_gap", "narrow_gap_closed")):
        doc = {"machine": "m", "commit": f"c{i}", "config": {}, "wall_s": 1.0, "loadavg": {"start": [i]},
               "setups": {scene: {}}, "rows": [dict(row, scene=scene)]}
        (tmp_path / "named").mkdir(exist_ok=True)
        (tmp_path / "named" / f"part{i}.json").write_text(json.dumps(doc))
    out = merge(["part0", "part1"], tmp_path, "merged")
    assert [r["scene"] for r in out["rows"]] == ["side_gap", "narrow_gap_closed"]
    assert [p["commit"] for p in out["parts"]] == ["c0", "c1"]
    assert set(out["setups"]) == {"side_gap", "narrow_gap_closed"}
    md = (tmp_path / "named" / "merged.md").read_text()
    assert "opened 2 s" in md and md.count("| drone_off_look |") == 4  # both tables, both scenes


def test_case23_merge_later_part_supersedes(tmp_path: Path) -> None:
    """A rerun part replaces the earlier row of the same (scene, experiment), in its place, and names itself."""
    from benchmarks.case23 import merge

    base = {"q": 2, "w_pi": 0.01, "perception": "off", "collisions": 0, "min_h_s": 0.05, "infeasible_qp": 0,
            "uncertainty_reduction": 0.5, "eig_acquired": 1.0, "h_s_probe_initial": 0.0, "h_s_probe_final": 0.0,
            "model": "unicycle", "backend": None, "task_unc_reduction": 0.5, "slack_active_frac": 0.0}
    old = [dict(base, scene="a", experiment="uni_off", reached=False, time_to_goal_s=None, t_goal_s=None),
           dict(base, scene="a", experiment="uni_soft", reached=True, time_to_goal_s=9.0, t_goal_s=9.0)]
    new = [dict(base, scene="a", experiment="uni_off", reached=True, time_to_goal_s=23.6, t_goal_s=23.6)]
    (tmp_path / "named").mkdir()
    for stem, rows, commit in (("old", old, "c0"), ("rerun", new, "c1")):
        doc = {"machine": "m", "commit": commit, "config": {}, "wall_s": 1.0, "loadavg": {}, "setups": {"a": {}},
               "rows": rows}
        (tmp_path / "named" / f"{stem}.json").write_text(json.dumps(doc))
    out = merge(["old", "rerun"], tmp_path, "merged")
    assert [(r["experiment"], r["reached"], r["part"]) for r in out["rows"]] == [
        ("uni_off", True, "rerun"), ("uni_soft", True, "old")]
    assert [p["commit"] for p in out["parts"]] == ["c0", "c1"]
