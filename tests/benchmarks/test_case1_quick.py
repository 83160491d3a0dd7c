"""benchmarks.case1 end to end on a small scene: the JSON has the issue's schema, the fast
barrier matches brute force along the trajectories, and the AV@R rows stay safe (ground
truth, every visited state)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

from tests.helpers_proc import ROOT, child_env

REQUIRED = {"scene", "n_splats", "method", "eps", "trajectories", "safe_rate", "goal_rate", "step_ms_median",
            "step_ms_p90", "min_dist", "control_dev", "progress", "no_path_pairs", "goal_rate_with_path"}


def test_case1_small_run_writes_the_table_schema(tmp_path: Path) -> None:
    stem = tmp_path / "case1_test"
    subprocess.run([sys.executable, "-m", "benchmarks.case1", "--scenes", "narrow_gap", "--trajectories", "3",
                    "--slow-trajectories", "1", "--steps", "300", "--out-stem", str(stem)],
                   cwd=ROOT, env=child_env(), check=True, timeout=300, capture_output=True)
    doc = json.loads(stem.with_suffix(".json").read_text())
    assert doc["machine"] and doc["commit"]
    rows = doc["rows"]
    assert {r["method"] for r in rows} == {"avar", "avar_planned", "avar_bruteforce", "safer_splat"}
    for r in rows:
        assert REQUIRED <= set(r), REQUIRED - set(r)
        assert 0.0 <= r["safe_rate"] <= 1.0 and 0.0 <= r["goal_rate"] <= 1.0
        assert r["step_ms_median"] > 0 and r["step_ms_p90"] >= r["step_ms_median"]
        assert math.isfinite(r["min_dist"]) and r["control_dev"] >= 0
        assert -1.0 <= r["progress"] <= 1.0
        assert (r["eps"] is None) == (r["method"] == "safer_splat")
    brute = next(r for r in rows if r["method"] == "avar_bruteforce")
    assert brute["h_rel_err_fast_vs_bruteforce"] <= 1e-9
    for r in rows:
        if r["method"] == "avar" and r["cbf"] == "braking":
            assert r["safe_rate"] == 1.0 and r["min_dist"] >= 0.0, r
    for r in rows:  # the planner + default filter rows: safe and arriving on this scene
        if r["method"] == "avar_planned":
            assert r["safe_rate"] == 1.0 and r["goal_rate"] == 1.0 and not r["no_path_pairs"], r
            assert r["plan_ms_median"] > 0 and "planned" in r["key"]
    md = stem.with_suffix(".md").read_text()
    assert md.count("| narrow_gap |") == len(rows)


def test_merge_joins_parts_in_scene_order_and_refuses_mixed_commits(tmp_path: Path) -> None:
    import pytest

    from benchmarks.case1 import merge

    def part(name, commit, scenes):
        rows = [{"scene": s, "n_splats": 1, "method": "avar", "eps": 0.75, "cbf": "braking", "trajectories": 1,
                 "safe_rate": 1.0, "goal_rate": 0.0, "step_ms_median": 0.3, "step_ms_p90": 0.4, "min_dist": 0.01,
                 "control_dev": 1.0} for s in scenes]
        f = tmp_path / f"{name}.json"
        f.write_text(json.dumps({"machine": "m", "commit": commit, "config": {"scenes": scenes}, "setup": {},
                                 "rows": rows}))
        return str(f)

    a = part("a", "c1", ["adirondacks", "stonehenge"])
    b = part("b", "c1", ["flightgate", "statues"])
    rows = merge([a, b], str(tmp_path / "joined"))
    assert [r["scene"] for r in rows] == ["stonehenge", "statues", "flightgate", "adirondacks"]
    assert json.loads((tmp_path / "joined.json").read_text())["commit"] == "c1"
    with pytest.raises(ValueError, match="different commits"):
        merge([a, part("c", "c2", ["statues"])], str(tmp_path / "bad"))
    assert not (tmp_path / "bad.json").exists()
