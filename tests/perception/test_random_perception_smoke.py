"""benchmarks.random_perception --quick: the random-family smoke run (issue 34; 2 procedural seeds, the drone,
60 ticks, off and soft rows), its JSON read back by json."""

from __future__ import annotations

import json
import math

from benchmarks.random_perception import ROWS, main


def test_quick_random_run(tmp_path) -> None:
    stem = str(tmp_path / "rp_quick")
    main(["--quick", "--stem", stem])
    doc = json.loads((tmp_path / "rp_quick.json").read_text())
    rows = doc["rows"]
    assert len(rows) == 2 and {r["seed"] for r in rows} == {0, 1}
    for r in rows:
        for key in ("family", "model", "seed", "payoff_ratio", "time_ratio", "collisions", "reached", "deadlock"):
            assert key in r
        assert r["family"] == "procedural" and r["model"] == "drone" and r["collisions"] == 0
        assert 0.0 <= r["payoff_off"] <= 1.0 and 0.0 <= r["payoff_soft"] <= 1.0 and r["n_decisive"] > 0
        assert r["payoff_ratio"] is None or math.isfinite(r["payoff_ratio"])
        assert 0.0 <= r["payoff_own_off"] <= 1.0 and 0.0 <= r["payoff_own_soft"] <= 1.0
        # the payoff ahead never exceeds the final belief's (views only lower pos_var)
        assert r["payoff_off"] <= r["payoff_final_off"] + 1e-12 and r["payoff_soft"] <= r["payoff_final_soft"] + 1e-12
    eps = doc["episodes"]
    assert [e["experiment"] for e in eps] == list(ROWS["drone"]) * 2
    # every view counts (t = 0 included): a view every 10 ticks over 60 ticks
    assert all(e["n_views_eig"] == e["views"] == 6 for e in eps)
    # both rows of a case are scored on the same set
    assert eps[0]["decisive_weight_sum"] == eps[1]["decisive_weight_sum"]
    assert "drone/procedural" in doc["summary"] and doc["predictions"]["drone"]["payoff_ratio_median"] == 1.3
