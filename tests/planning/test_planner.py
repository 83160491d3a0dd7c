"""The planner: risk grid against the brute-force barrier, A* against Dijkstra, plans that are
checked, smooth and followable, reasons when no path exists, and the in-process loop."""

import math

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from shared.maps.scenes import Box, Rect, SceneBuilder, make_scene
from shared.params import Params
from shared.planning.grid import build_risk_grid
from shared.planning.navigate import navigate
from shared.planning.path import Planner, arc_length, curvature
from shared.planning.search import astar, clearance_penalty
from shared.safety.barrier import BruteForceBarrier, SafetyBarrier
from shared.safety.dynamics import DoubleIntegrator3D

PRM = Params(h_margin=0.04, v_max=1.0, control_hz=20.0)


def box_world(pocket: bool = False):
    """A wall between start and goal (a goal behind it), and a closed hollow box (a pocket)."""
    b = SceneBuilder(seed=3, density=900.0)
    b.add(Rect((0.0, 0.0, 1.0), (3.0, 2.0), R=np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], float)), rgb=(0.5, 0.5, 0.5))
    b.add(Box((2.5, 2.5, 1.0), (1.2, 1.2, 1.2)), rgb=(0.6, 0.4, 0.3))
    return b.build("walls", fly_height=1.0, description="a wall and a closed box", start_radius=2.0)


@pytest.fixture(scope="module")
def world():
    scene = box_world()
    bar = SafetyBarrier(scene.map, PRM.eps, PRM.beta, PRM.r_v)
    return scene, bar, Planner(scene.map, PRM, bar)


def test_risk_grid_is_the_soft_min_below_its_cut():
    scene = box_world()
    bf = BruteForceBarrier(scene.map, PRM.eps, PRM.beta, PRM.r_v)
    g = build_risk_grid(scene.map, PRM.eps, PRM.beta, PRM.r_v, np.array([-1.0, -1.0, 0.6]),
                        np.array([1.0, 1.0, 1.4]), 0.1, h_free=0.14)
    rng = np.random.default_rng(0)
    idx = np.argwhere(g.h < g.h_cut - 0.02)
    assert len(idx) > 50
    for ijk in idx[rng.choice(len(idx), 60, replace=False)]:
        h_true = bf.h(g.centre(ijk))
        # missing far splats can only raise h, the saturation term lowers it: both by little
        assert g.h[tuple(ijk)] == pytest.approx(h_true, abs=0.02)
    # free voxels are free for the exact barrier too, up to that error
    free = np.argwhere(g.free)
    for ijk in free[rng.choice(len(free), 60, replace=False)]:
        assert bf.h(g.centre(ijk)) >= g.h_free - 0.02


def test_astar_cost_matches_dijkstra_and_weighted_stays_within_its_bound():
    rng = np.random.default_rng(4)
    free = rng.uniform(size=(9, 8, 5)) > 0.25
    free[0, 0, 0] = free[8, 7, 4] = True
    penalty = clearance_penalty(rng.uniform(0.0, 0.6, free.shape), 0.35, 2.0)
    nx, ny, nz = free.shape
    rows, cols, w = [], [], []
    for i, j, k in np.argwhere(free):
        for d in np.argwhere(np.ones((3, 3, 3))) - 1:
            a, b, c = i + d[0], j + d[1], k + d[2]
            if (d == 0).all() or not (0 <= a < nx and 0 <= b < ny and 0 <= c < nz) or not free[a, b, c]:
                continue
            rows.append((i * ny + j) * nz + k)
            cols.append((a * ny + b) * nz + c)
            w.append(0.1 * np.linalg.norm(d) * (1 + 0.5 * (penalty[i, j, k] + penalty[a, b, c])))
    graph = coo_matrix((w, (rows, cols)), shape=(free.size, free.size)).tocsr()
    best = dijkstra(graph, indices=0)[free.size - 1]

    def cost(path):
        return sum(0.1 * np.linalg.norm(q - p) * (1 + 0.5 * (penalty[tuple(p)] + penalty[tuple(q)]))
                   for p, q in zip(path[:-1], path[1:]))

    path, _ = astar(free, penalty, (0, 0, 0), (8, 7, 4), 0.1, h_weight=1.0)
    if math.isinf(best):
        assert len(path) == 0
        return
    assert all(free[tuple(p)] for p in path)
    assert np.abs(np.diff(path, axis=0)).max() <= 1
    assert cost(path) == pytest.approx(best, rel=1e-9)
    path15, _ = astar(free, penalty, (0, 0, 0), (8, 7, 4), 0.1, h_weight=1.5)
    assert cost(path15) <= 1.5 * best + 1e-9


def test_goal_behind_a_wall_gets_a_checked_smooth_followable_plan(world):
    scene, bar, planner = world
    bf = BruteForceBarrier(scene.map, PRM.eps, PRM.beta, PRM.r_v)
    start, goal = np.array([-1.5, 0.0, 1.0]), np.array([1.5, 0.0, 1.0])
    assert bf.h(0.5 * (start + goal)) < 0  # the straight line goes through the wall
    plan = planner.plan(start, goal)
    assert plan.ok, plan.detail
    h = np.array([bf.h(p) for p in plan.points])
    assert h[1:].min() >= planner.h_check - 1e-9 * max(1.0, abs(planner.h_check))
    np.testing.assert_allclose(plan.points[0], start)
    np.testing.assert_allclose(plan.points[-1], goal)
    ds = np.diff(plan.s)
    assert ds.max() <= planner.opt.ds + 1e-9
    # speed profile: within v_max, stops at the goal, lateral and tangential accelerations bounded
    v = plan.speed
    assert v.max() <= PRM.v_max + 1e-12 and v[-1] == 0.0
    a_lat = planner.opt.a_lat_frac * PRM.a_max
    a_tan = (1 - planner.opt.a_lat_frac) * PRM.a_max
    assert np.all(v ** 2 * curvature(plan.points) <= a_lat * (1 + 1e-6))
    assert np.all(np.abs(np.diff(v ** 2)) / (2 * ds) <= a_tan * (1 + 1e-6))
    assert plan.length == pytest.approx(arc_length(plan.points)[-1])


def test_goal_inside_an_obstacle_is_refused_with_a_reason(world):
    _, _, planner = world
    plan = planner.plan(np.array([-1.5, 0.0, 1.0]), np.array([0.0, 0.0, 1.0]))  # on the wall
    assert not plan.ok and plan.reason == "goal_in_obstacle"
    assert "h_s" in plan.detail


def test_goal_outside_the_map_is_refused(world):
    _, _, planner = world
    plan = planner.plan(np.array([-1.5, 0.0, 1.0]), np.array([40.0, 0.0, 1.0]))
    assert not plan.ok and plan.reason == "outside_map" and "bounds" in plan.detail


def test_goal_in_an_enclosed_pocket_has_no_path(world):
    scene, bar, planner = world
    goal = np.array([2.5, 2.5, 1.0])  # the centre of the closed box: free, but enclosed
    assert bar.h(goal) > planner.h_check
    plan = planner.plan(np.array([-1.5, 0.0, 1.0]), goal)
    assert not plan.ok and plan.reason == "no_path"


def test_navigate_reaches_a_goal_behind_a_wall_safely(world):
    scene, bar, planner = world
    bf = BruteForceBarrier(scene.map, PRM.eps, PRM.beta, PRM.r_v)
    r = navigate(scene.map, np.array([-1.5, 0.3, 1.0]), np.array([1.5, -0.3, 1.0]), DoubleIntegrator3D(), PRM,
                 barrier=bar, planner=planner, duration_s=30.0)
    assert r.reached, (r.reason, r.detail)
    assert min(bf.h(p) for p in r.positions) >= 0.0  # ground truth at every tick
    assert r.progress == pytest.approx(1.0, abs=0.11)


def test_navigate_on_the_real_donut_reaches_its_goal():
    try:
        scene = make_scene("donut")
    except (FileNotFoundError, ValueError) as e:  # pragma: no cover
        pytest.skip(f"donut PLY not available: {e}")
    bf = BruteForceBarrier(scene.map, PRM.eps, PRM.beta, PRM.r_v)
    start, goal = np.array([-2.8, 0.4, 0.3]), np.array([2.8, -0.4, 0.3])
    r = navigate(scene.map, start, goal, DoubleIntegrator3D(), PRM, duration_s=30.0)
    assert r.reached, (r.reason, r.detail)
    assert min(bf.h(p) for p in r.positions[::2]) >= 0.0
