"""The scenes of benchmarks.case23 where looking matters (docs/experiments/case23/README.md): each gap is closed under
the prior (h_s < 0, the planner goes the long way) and open on the mean map (the planner passes it)."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.case23 import PLAN_OPTIONS, SETUPS, _barrier, load_setup
from shared.params import Params
from shared.planning.path import Planner


@pytest.mark.parametrize("name", ["side_gap", "narrow_gap_closed", "deep_slot", "side_door", "side_door_behind"])
def test_gap_closed_under_the_prior_open_on_the_mean(name: str) -> None:
    s = SETUPS[name]
    gt, height, _ = load_setup(s)
    params = Params()
    probe = np.array([s.probe[0], s.probe[1], height])
    start, goal = np.array([*s.start[:2], height]), np.array([*s.goal, height])
    passes = {}
    for label, m in (("prior", gt.with_pos_var(np.full(len(gt), s.v0, np.float32))), ("mean", gt.with_pos_var(None))):
        b = _barrier(m, params)
        plan = Planner(m, params, b, height=height, options=PLAN_OPTIONS).plan(start, goal)
        assert plan.ok, (label, plan.reason)
        short_probe = np.array(s.short_probe or s.probe)
        passes[label] = float(np.min(np.linalg.norm(plan.points[:, :2] - short_probe, axis=1))) <= 0.6
        if label == "prior":
            assert b.h(probe) < 0
    assert passes == {"prior": False, "mean": True}


@pytest.mark.slow
def test_look_phase_heads_for_the_blocked_short_way() -> None:
    """The look-ahead phase (docs/experiments/case23/README.md): while the short way is blocked only under
    the belief the route followed is the mean-map one (towards the gap); without it the robot sets off the long way.
    3 s of side_gap with perception off (the phase is a route policy, the control row of the issue)."""
    from benchmarks.case23 import EXPERIMENTS, Config, run

    s = SETUPS["side_gap"]
    gt, height, maskable = load_setup(s)
    cfg = Config(plots=False, max_steps=60)
    y_end = {}
    for name in ("drone_off_look", "drone_off"):
        row, series = run(s, EXPERIMENTS[name], cfg, gt, height, maskable)
        assert row["collisions"] == 0 and row["min_h_s"] >= 0
        y_end[name] = series["y"][-1]
    assert y_end["drone_off_look"] > 0.3  # towards the gap at y = +1.6
    assert y_end["drone_off"] < -0.3  # round the lower wall end
