"""A gap that stays closed after looking (issue 32), through the services: the looking planner
decides look_then_pass (its prediction says the views open the gap), the robot holds at the
viewpoint and looks, but the map store does not fuse the views (no --fuse-observations: the
prediction is wrong), so the belief keeps the gap closed; after the hold the planner falls back
(plan_kind fallback, the reason) and the robot takes the long way round the wall, never the gap;
goal reached, h_s >= 0 at every tick, no contact (tests/lookpass_stack.py has the stack)."""

from __future__ import annotations

import numpy as np
import pytest

from tests.lookpass_stack import check_safe, held_at, in_gap, run_look

HOLD_S = 3.0
WALL_ENDS = (-2.4, 3.2)  # the wall's ends in y (tests/lookpass_stack.py's side_gap)


@pytest.mark.slow
def test_a_gap_that_stays_closed_after_looking_is_never_entered(tmp_path):
    run = run_look(tmp_path, fuse=False, hold_s=HOLD_S)
    plans = run["plans"]
    assert run["final"] == "reached", (run["final"], [p.get("decision") for p in plans], run["logs"]["planner"][-3000:])
    first = plans[0]
    assert first["plan_kind"] == "look_then_pass" and first["look"] is not None, first.get("decision")
    assert held_at(run, first["look"]), "the controller never held at the viewpoint"
    after = [p for p in plans if p["plan_version"] > first["plan_version"]]
    assert after and after[0]["plan_kind"] == "fallback" and after[0]["look"] is None, after[:1]
    assert "did not open" in after[0]["decision"], after[0]["decision"]
    assert all(p["plan_kind"] == "fallback" for p in after)
    ys = np.asarray(after[0]["points"])[:, 1]
    assert ys.min() < WALL_ENDS[0] or ys.max() > WALL_ENDS[1], (ys.min(), ys.max())  # round an end: the long way
    assert not any(in_gap(np.asarray(s["x"])) for s in run["states"])  # never the gap
    check_safe(run)
    print(f"the gap stayed closed: decided in {run['decided_s']:.1f} s, goal reached {run['took_s']:.1f} s "
          f"after it was set, {len(plans)} plans")
