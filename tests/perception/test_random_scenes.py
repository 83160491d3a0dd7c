"""shared.maps.scenes.random_perception: deterministic per seed, obstacles where the family says (issue 34)."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.case23 import PLAN_OPTIONS, VIEW, _barrier
from benchmarks.random_perception import case_setup
from shared.maps.scenes import KIND_OBJECT, make_scene
from shared.maps.scenes.random_perception import END_CLEARANCE, FAMILIES, KINDS, random_case, random_perception_scene
from shared.params import Params
from shared.perception.belief import MapBelief
from shared.planning.path import Planner


@pytest.mark.parametrize("family", FAMILIES)
def test_same_seed_same_case(family: str) -> None:
    for seed in (0, 7, 29):
        assert random_case(family, seed) == random_case(family, seed)
    assert random_case(family, 1) != random_case(family, 2)


def test_same_seed_same_scene() -> None:
    a, b = random_perception_scene(3), random_perception_scene(3)
    np.testing.assert_array_equal(a.map.means, b.map.means)
    np.testing.assert_array_equal(a.map.opacities, b.map.opacities)
    assert len(make_scene("random_perception", 3).map) == len(a.map)
    assert not np.array_equal(random_perception_scene(4).map.means[:50], a.map.means[:50])


def test_obstacles_keep_off_the_ends_and_kinds_vary() -> None:
    seen = set()
    for seed in range(30):
        c = random_case("procedural", seed)
        assert 1 <= len(c.obstacles) <= 3 and sum(k == "across" for k in c.kinds) <= 1
        seen.update(c.kinds)
        sc = random_perception_scene(seed)
        ends = np.array([[*c.start[:2], sc.fly_height], [*c.goal, sc.fly_height]])
        obj = sc.map.means[sc.kinds == KIND_OBJECT]  # floaters keep 0.6 m in 3D only (builder.CLEARANCE + 0.1)
        d = np.linalg.norm(obj[:, None, :2] - ends[None, :, :2], axis=2)
        assert d.min() > END_CLEARANCE - 0.1
    assert seen == set(KINDS)


def test_donut_pairs_go_round_the_ring() -> None:
    for seed in range(30):
        c = random_case("donut", seed)
        a, b = np.array(c.start[:2]), np.array(c.goal)
        assert 2.5 <= np.linalg.norm(a) <= 3.2 and 2.5 <= np.linalg.norm(b) <= 3.2
        ang = abs((np.arctan2(b[1], b[0]) - np.arctan2(a[1], a[0]) + np.pi) % (2 * np.pi) - np.pi)
        assert ang >= 0.55 * np.pi - 1e-9


def test_bad_family_and_seed() -> None:
    with pytest.raises(ValueError, match="family"):
        random_case("nope", 0)
    with pytest.raises(ValueError, match="seed"):
        random_case("donut", -1)


@pytest.mark.parametrize("seed", [1, 3, 21])
def test_goal_beyond_the_obstacles_has_a_route(seed: int) -> None:
    """Seeds whose goal lies more than the default 2 m pad beyond every splat: the planner refused it as
    outside the map and both rows deadlocked at the start. The case's plan options cover the workspace."""
    setup, gt, height, _ = case_setup("procedural", seed)
    belief, p = MapBelief(gt, setup.v0, view=VIEW), Params()
    start, goal = np.array([*setup.start[:2], height]), np.array([*setup.goal, height])
    default = Planner(belief.map, p, _barrier(belief.map, p), height=height, options=PLAN_OPTIONS).plan(start, goal)
    assert not default.ok and default.reason == "outside_map"  # what the first run met
    plan = Planner(belief.map, p, _barrier(belief.map, p), height=height, options=setup.plan_options).plan(start, goal)
    assert plan.ok, plan.detail
    assert setup.plan_options.pad > PLAN_OPTIONS.pad
