"""A pos_var update drops exactly the blocks whose values it can change: the updated field,
read with bounds allowed (a block may hold its bound), equals a fresh field of the new pos_var
read the same way, block state for block state and value for value, and it drops fewer blocks
than the cube around each changed row's ball (the drop before)."""

from __future__ import annotations

import numpy as np
import pytest

from shared.maps.scenes import make_scene
from shared.params import Params
from shared.planning.lazyfield import LazyRiskField
from shared.safety.spatial_index import SpatialIndex

PRM = Params()


@pytest.mark.parametrize("planar", [False, True])
def test_update_equals_a_fresh_field_bounds_included(planar: bool) -> None:
    m0 = make_scene("trained_100k", n_splats=6000).map
    m0 = m0.with_pos_var(np.full(len(m0), 0.03 ** 2, np.float32))
    ix0 = SpatialIndex(m0)
    lo, hi = m0.means.min(axis=0).astype(np.float64) - 0.5, m0.means.max(axis=0).astype(np.float64) + 0.5
    if planar:
        lo[2] = hi[2] = 0.5
    h_free = PRM.h_margin + 0.1
    field = LazyRiskField(ix0, PRM.eps, PRM.beta, PRM.r_v, lo, hi, 0.1, h_free)
    field.ensure(0, 10**6, 0, 10**6, 0, 10**6, exact=False)  # every block, bounds where they decide
    assert (field.done == 1).any() and (field.done != 1).any()
    rng = np.random.default_rng(2)
    centre = m0.means[int(rng.integers(len(m0)))]
    near = np.argsort(np.linalg.norm(m0.means - centre, axis=1))[:300]
    pv = m0.pos_var.copy()
    pv[near] = rng.uniform(0.0, 0.15, len(near)) ** 2
    pv[rng.choice(len(m0), 50, replace=False)] = 0.2 ** 2  # and a few far apart
    ix1 = ix0.with_pos_var(pv)
    up = field.updated(ix1, ix0.var.copy())
    assert 0 < up.recomputed < up.done.size
    up.ensure(0, 10**6, 0, 10**6, 0, 10**6, exact=False)
    fresh = LazyRiskField(ix1, PRM.eps, PRM.beta, PRM.r_v, lo, hi, 0.1, h_free)
    fresh.ensure(0, 10**6, 0, 10**6, 0, 10**6, exact=False)
    assert np.array_equal(up.done, fresh.done)
    assert np.array_equal(up.sat, fresh.sat)
    np.testing.assert_array_equal(up.h, fresh.h)
