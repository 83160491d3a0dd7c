"""The lazy field's decided blocks (shared.planning.lazy_kernels): a voxel whose partial sum
passed S_stop holds an upper bound of the build's h that is still below h_free (so free and
blocked are the build's), every other voxel of the block holds the build's value bit for bit,
and a sample that needs a bounded corner gets the build's value there (the voxel made exact)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from shared.maps.scenes import make_scene
from shared.params import Params
from shared.planning.grid import build_risk_grid
from shared.planning.lazyfield import LazyFree, LazyRiskField
from shared.safety.spatial_index import SpatialIndex

PRM = Params()


@pytest.fixture(scope="module")
def scene():
    return make_scene("trained_100k", n_splats=6000)


def _grids(scene, planar):
    m = scene.map.with_pos_var(np.full(len(scene.map), 0.03 ** 2, np.float32))
    ix = SpatialIndex(m)
    lo, hi = m.means.min(axis=0).astype(np.float64) - 0.5, m.means.max(axis=0).astype(np.float64) + 0.5
    if planar:
        lo[2] = hi[2] = 0.5
    h_free = PRM.h_margin + 0.1
    full = build_risk_grid(ix, PRM.eps, PRM.beta, PRM.r_v, lo, hi, 0.1, h_free)
    return full, LazyRiskField(ix, PRM.eps, PRM.beta, PRM.r_v, lo, hi, 0.1, h_free)


def _state(field: LazyRiskField, state: int) -> np.ndarray:
    b = field.bsz
    m = np.repeat(np.repeat(np.repeat(field.done == state, b[0], 0), b[1], 1), b[2], 2)
    return m[: field.dims[0], : field.dims[1], : field.dims[2]]


def test_stop_threshold_blocks_for_good():
    """S_stop: any sum past it gives h below h_free by far more than the rounding of h."""
    beta = PRM.beta
    for gap in (1e-4, 0.01, 0.18, 1.0):  # h_cut - h_free
        h_free = 0.11
        h_cut = h_free + gap
        s_stop = math.expm1(beta * gap) * (1.0 + 1e-6) + 1e-6
        for S in (s_stop * (1 + 1e-15), s_stop * 1.5, s_stop * 1e6):
            assert h_cut - math.log1p(S) / beta < h_free - 1e-12


@pytest.mark.parametrize("planar", [False, True])
def test_decided_blocks(scene, planar):
    full, lazy = _grids(scene, planar)
    lazy.ensure(0, 10**6, 0, 10**6, 0, 10**6, exact=False)  # every block: bound, decided or exact
    dec = _state(lazy, 3)
    assert lazy.blocks_decided > 0 and dec.any()
    sat = lazy.sat.copy()
    assert sat.any() and not sat[~dec].any()  # only decided blocks hold upper bounds
    exact = ~sat & (dec | _state(lazy, 2))
    np.testing.assert_array_equal(lazy.h[exact], full.h[exact])  # bit for bit
    assert np.all(lazy.h[sat] >= full.h[sat]) and np.all(lazy.h[sat] < lazy.h_free)  # an upper bound, blocked
    np.testing.assert_array_equal(lazy.h >= lazy.h_free, full.free)  # the build's free set
    # samples: the build's value wherever it is below h_free, the same comparisons everywhere
    rng = np.random.default_rng(3)
    near = np.argwhere(sat)[rng.choice(int(sat.sum()), 200)]  # cells with bounded corners
    pts = lazy.lo + (near + rng.uniform(-1, 1, near.shape) * np.array([1, 1, 0 if planar else 1])) * lazy.res
    got, want = lazy.sample(pts), full.sample(pts)
    low = want < lazy.h_free
    assert low.any()
    np.testing.assert_array_equal(got[low], want[low])
    np.testing.assert_array_equal(got >= lazy.h_free, want >= lazy.h_free)
    assert lazy.counts[1] > 0  # voxels made exact one at a time ...
    made = ~lazy.sat & sat
    assert made.any()
    np.testing.assert_array_equal(lazy.h[made], full.h[made])  # ... to the build's values
    # an exact read of a box (LazyFree) makes its decided blocks exact
    free = LazyFree(lazy)
    ijk = np.argwhere(lazy.sat)[0]
    assert not free[tuple(int(v) for v in ijk)]
    assert not lazy.sat[tuple(int(v) for v in ijk)]
    np.testing.assert_array_equal(lazy.h[_state(lazy, 2)], full.h[_state(lazy, 2)])
    lazy.ensure(0, 10**6, 0, 10**6, 0, 10**6, exact=True)
    np.testing.assert_array_equal(lazy.h, full.h)
    assert not lazy.sat.any()
