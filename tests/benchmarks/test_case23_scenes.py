"""The scenes of benchmarks.case23 where looking matters (docs/case23.md): each gap is closed under
the prior (h_s < 0, the planner goes the long way) and open on the mean map (the planner passes it)."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.case23 import PLAN_OPTIONS, SETUPS, _barrier, load_setup
from shared.params import Params
from shared.planning.path import Planner


@pytest.mark.parametrize("name", ["side_gap", "narrow_gap_closed"])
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
        passes[label] = float(np.min(np.linalg.norm(plan.points[:, :2] - probe[:2], axis=1))) <= 0.6
        if label == "prior":
            assert b.h(probe) < 0
    assert passes == {"prior": False, "mean": True}
