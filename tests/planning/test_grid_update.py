"""A pos_var-only update of the planner's risk grid equals a rebuild, voxel for voxel."""

from __future__ import annotations

import numpy as np
import pytest

from shared.maps.scenes import antipodal_pairs, make_scene
from shared.params import Params
from shared.planning.grid import GridSource, build_risk_grid, update_risk_grid
from shared.planning.path import Planner
from shared.safety.barrier import SafetyBarrier
from shared.safety.spatial_index import SpatialIndex

PRM = Params()


@pytest.fixture(scope="module")
def scene():
    return make_scene("trained_100k", n_splats=6000)


def _box(m):
    lo, hi = m.means.min(axis=0).astype(np.float64) - 0.5, m.means.max(axis=0).astype(np.float64) + 0.5
    return lo, hi


@pytest.mark.parametrize("planar", [False, True])
@pytest.mark.parametrize("where", ["local", "spread", "map_rows"])
def test_update_equals_rebuild(scene, planar, where):
    rng = np.random.default_rng(0)
    m0 = scene.map.with_pos_var(np.full(len(scene.map), 0.05 ** 2, np.float32))
    ix0 = SpatialIndex(m0)
    lo, hi = _box(m0)
    if planar:
        lo[2] = hi[2] = 0.5
    mu = m0.means.astype(np.float64)
    if where == "spread":
        idx = rng.choice(len(m0), 200, replace=False)
    else:  # the splats one view sees: the nearest to a point at the fly height
        c = np.array([np.median(mu[:, 0]), np.median(mu[:, 1]), 0.5])
        idx = np.argsort(((mu - c) ** 2).sum(axis=1))[:200]
    pv = m0.pos_var.astype(np.float64).copy()
    pv[idx[:150]] *= 0.3  # observed: shrinks
    pv[idx[150:]] = 0.25 ** 2  # grows (more voxels touched than before)
    m1 = m0.with_pos_var(pv.astype(np.float32))
    ix1 = ix0.updated(m1)
    src0, src1 = (ix0, ix1) if where != "map_rows" else (GridSource.of(m0), GridSource.of(m1))
    g0 = build_risk_grid(src0, PRM.eps, PRM.beta, PRM.r_v, lo, hi, 0.1, 0.1)
    g1 = update_risk_grid(g0, src1, src0.var)
    ref = build_risk_grid(src1, PRM.eps, PRM.beta, PRM.r_v, lo, hi, 0.1, 0.1)
    assert np.array_equal(g1.h, ref.h)
    assert not np.array_equal(g1.h, g0.h)  # the update did change voxels
    if where == "spread":
        assert g1.recomputed == g1.h.size  # most of the grid: recomputed whole
    else:
        assert 0 < g1.recomputed < 0.4 * g1.h.size
    assert np.array_equal(g0.h, build_risk_grid(src0, PRM.eps, PRM.beta, PRM.r_v, lo, hi, 0.1, 0.1).h)  # unchanged
    # the index-order and map-order builds give the same field up to rounding in the summation order
    np.testing.assert_allclose(build_risk_grid(m1, PRM.eps, PRM.beta, PRM.r_v, lo, hi, 0.1, 0.1).h,
                               build_risk_grid(ix1, PRM.eps, PRM.beta, PRM.r_v, lo, hi, 0.1, 0.1).h, rtol=0, atol=1e-12)
    # no change: the same grid
    assert update_risk_grid(g1, src1, src1.var).h is g1.h


def test_planner_on_an_updated_grid_plans_as_on_a_rebuilt_one(scene):
    m0 = scene.map
    ix0 = SpatialIndex(m0)
    bar = SafetyBarrier.from_index(ix0, PRM.eps, PRM.beta, PRM.r_v, PRM.barrier_tol)
    p0 = Planner(m0, PRM, bar, grid_source=ix0)
    starts, goals = antipodal_pairs(scene, 1)
    start, goal = starts[0], goals[0]
    pts = np.stack([start, goal])
    g0, _ = p0.grid_for(pts)
    pv = np.zeros(len(m0), np.float32)
    pv[::7] = 0.1 ** 2
    m1 = m0.with_pos_var(pv)
    ix1 = ix0.updated(m1)
    bar1 = SafetyBarrier.from_index(ix1, PRM.eps, PRM.beta, PRM.r_v, PRM.barrier_tol)
    fast = Planner(m1, PRM, bar1, grid_source=ix1)
    fast.set_grid(update_risk_grid(g0, ix1, ix0.var))
    slow = Planner(m1, PRM, bar1, grid_source=ix1)
    a, b = fast.plan(start, goal), slow.plan(start, goal)
    assert a.grid_ms == 0.0 and b.grid_ms > 0.0  # the fast one used its updated grid
    assert a.ok == b.ok and a.reason == b.reason
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(fast.penalty, slow.penalty)


def test_a_planner_takes_the_map_bounds_from_its_index(scene):
    """Planner with the map's SpatialIndex as grid source: the same map bounds as from the means
    (bitwise), without a pass over them; another map's index is not trusted for them."""
    m = scene.map
    ix = SpatialIndex(m)
    bar = SafetyBarrier.from_index(ix, PRM.eps, PRM.beta, PRM.r_v, PRM.barrier_tol)
    with_index, without = Planner(m, PRM, bar, grid_source=ix), Planner(m, PRM, bar)
    np.testing.assert_array_equal(with_index._map_lo, without._map_lo)
    np.testing.assert_array_equal(with_index._map_hi, without._map_hi)
    means = m.means.astype(np.float64)
    np.testing.assert_array_equal(without._map_lo, means.min(axis=0))
    half = m.subset(np.arange(len(m) // 2))
    other = Planner(half, PRM, bar, grid_source=ix)  # a different size: bounds from its own means
    np.testing.assert_array_equal(other._map_lo, half.means.astype(np.float64).min(axis=0))
    np.testing.assert_array_equal(other._map_hi, half.means.astype(np.float64).max(axis=0))
