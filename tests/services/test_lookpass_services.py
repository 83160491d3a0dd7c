"""Look-then-pass through the services (issue 32): the looking planner decides look_then_pass on
the side_gap belief (the gap closed by the wall's uncertainty), the controller aims the camera at
the passage on the approach to the viewpoint (and holds there while it is still closed), the
simulator's views of it are fused by the map store, the planner re-checks on the new versions and
sends the route through the gap as soon as it opens; the goal is reached, h_s >= 0 at every tick,
no contact with the ground truth (tests/lookpass_stack.py has the stack)."""

from __future__ import annotations

import numpy as np
import pytest

from tests.lookpass_stack import check_safe, held_at, in_gap, run_look


@pytest.mark.slow
def test_look_then_pass_opens_the_gap_through_the_services(tmp_path):
    run = run_look(tmp_path, fuse=True)
    plans = run["plans"]
    assert run["final"] == "reached", (run["final"], [p.get("decision") for p in plans], run["logs"]["planner"][-3000:])
    first = plans[0]
    assert first["plan_kind"] == "look_then_pass" and first["look"] is not None, first.get("decision")
    look = first["look"]
    assert look["n_looks"] >= 1 and first["viewpoint"] == look["viewpoint"]
    assert np.linalg.norm(np.asarray(first["points"])[-1] - np.asarray(look["viewpoint"])) < 0.05  # ends there
    held = held_at(run, look)  # (none when the passage opened on the approach)
    # the camera aimed at the passage on the approach (the controller's look_yaw from APPROACH_M on)
    vp = np.asarray(look["viewpoint"])
    aimed = [o for o in run["obs"] if abs(o["pose"]["yaw"] - look["yaw"]) < 1e-6]
    assert any(np.linalg.norm(np.asarray(o["pose"]["position"]) - vp) > 0.4 for o in aimed), \
        [(o["pose"]["position"], o["pose"]["yaw"]) for o in run["obs"]][:20]
    after = [p for p in plans[1:] if p["plan_version"] > first["plan_version"]]
    assert after and after[0]["plan_kind"] == "look_then_pass" and after[0]["look"] is None, after[:1]
    assert "opened" in after[0]["decision"], after[0]["decision"]
    assert after[0]["map_version"] > first["map_version"]  # made on a map the views changed
    assert any(in_gap(np.asarray(s["x"])) for s in run["states"])  # through the gap
    assert any(t.get("plan_kind") == "look_then_pass" for t in run["telemetry"])
    check_safe(run)
    print(f"look-then-pass through the services: decided in {run['decided_s']:.1f} s, goal reached "
          f"{run['took_s']:.1f} s after it was set, t_goal {run['t_goal_s']:.1f} s, held {len(held)} ticks, "
          f"{len(aimed)} views aimed, {len(plans)} plans; {after[0]['decision']}")
