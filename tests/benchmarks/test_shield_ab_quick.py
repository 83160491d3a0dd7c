"""benchmarks.shield_ab, short: both sides decide alike (the fused shield moves no decision) and the JSON is written."""

import json

from benchmarks import shield_ab


def test_shield_ab_short_run(tmp_path):
    out = tmp_path / "ab.json"
    assert shield_ab.main(["--scene", "indoor_100k", "--models", "double_integrator", "--alternations", "2",
                           "--legs", "1", "--steps", "40", "--out", str(out)]) == 0
    rows = json.loads(out.read_text())["rows"]
    assert [r["model"] for r in rows] == ["double_integrator"] and rows[0]["decisions_identical"]
    assert rows[0]["new"]["p99_ms"] > 0 and rows[0]["old"]["p99_ms"] > 0
