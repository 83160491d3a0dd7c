"""The site planner (services.planner --robots): one map, index and risk grid for every robot, a
route and a position per robot, each robot's routes on its own plan/path key."""

from __future__ import annotations

import numpy as np
import pytest

from services.planner.service import PlannerConfig, PlannerService
from shared.maps.scenes import make_scene
from shared.wire.keys import Keys

SITE = Keys("site", "splatpilot", "site")


class FakeNode:
    keys = SITE

    def __init__(self) -> None:
        self.published: list[tuple[str, str, dict]] = []

    def publish(self, key, kind, body, **kw):
        self.published.append((key, kind, body))


def test_every_robot_gets_its_own_route_on_one_grid(monkeypatch) -> None:
    monkeypatch.setenv("SPLATPILOT_MAP_DIR", "off")
    node = FakeNode()
    svc = PlannerService(PlannerConfig(model="double_integrator", robots=("r0", "r1"), site="site"), node)
    m = make_scene("pocket").map
    svc.apply_map(1, m)
    n = 7  # double integrator: x = [p, v]
    starts = {"r0": np.array([-2.6, 0.0, 0.6]), "r1": np.array([-2.6, -1.5, 0.6])}
    for r, p in starts.items():
        svc.on_state({"x": [*p, 0.0, 0.0, 0.0][:n]}, r)
    assert all(svc.positions[r] is not None for r in ("r0", "r1"))
    goal = [2.6, 0.0, 0.6]  # behind the wall (as test_planner_service)
    b0 = svc.on_request({"goal_id": "g0", "goal": goal}, "r0")
    b1 = svc.on_request({"goal_id": "g1", "goal": goal}, "r1")
    assert b0["ok"] and b1["ok"], (b0["reason"], b0["detail"], b1["reason"], b1["detail"])
    np.testing.assert_allclose(b0["points"][0], starts["r0"], atol=1e-9)  # each from its own robot
    np.testing.assert_allclose(b1["points"][0], starts["r1"], atol=1e-9)
    assert [k for k, _, _ in node.published] == [Keys("r0", "splatpilot", "site").plan_path,
                                                 Keys("r1", "splatpilot", "site").plan_path]
    assert b1["plan_version"] > b0["plan_version"]
    assert svc.counters["grid_builds"] == 1  # one grid serves both
    # a map change replans the goal of every robot, each on its own key
    svc._replan_active("map version 2")
    assert svc.counters["replans_map"] == 2
    assert {k for k, _, _ in node.published[-2:]} == {Keys(r, "splatpilot", "site").plan_path for r in ("r0", "r1")}
    with pytest.raises(ValueError, match="r2"):  # a robot it has never seen, with no start
        svc.on_request({"goal_id": "g2", "goal": goal}, "r2")
