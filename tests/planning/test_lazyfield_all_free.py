"""LazyRiskField.all_free (string pulling's segment test, read in order and stopping at the first
blocked sample) gives np.all(sample(points) >= h_free) on every segment, on fields in any state,
and reads fewer blocks than sampling the whole segment; _rows_near's rows come in row order (the
block sums rely on it instead of sorting them)."""

from __future__ import annotations

import numpy as np
import pytest

from shared.maps.scenes import make_scene
from shared.params import Params
from shared.planning.grid import _rows_near, build_risk_grid
from shared.planning.lazyfield import LazyRiskField
from shared.safety.spatial_index import SpatialIndex

PRM = Params()


@pytest.mark.parametrize("planar", [False, True])
def test_all_free_equals_sampling(planar: bool) -> None:
    m = make_scene("trained_100k", n_splats=6000).map
    m = m.with_pos_var(np.full(len(m), 0.03 ** 2, np.float32))
    ix = SpatialIndex(m)
    lo, hi = m.means.min(axis=0).astype(np.float64) - 0.5, m.means.max(axis=0).astype(np.float64) + 0.5
    if planar:
        lo[2] = hi[2] = 0.5
    h_free = PRM.h_margin + 0.1
    full = build_risk_grid(ix, PRM.eps, PRM.beta, PRM.r_v, lo, hi, 0.1, h_free)
    early = LazyRiskField(ix, PRM.eps, PRM.beta, PRM.r_v, lo, hi, 0.1, h_free)  # all_free only
    whole = LazyRiskField(ix, PRM.eps, PRM.beta, PRM.r_v, lo, hi, 0.1, h_free)  # sample only
    rng = np.random.default_rng(3)
    answers = {True: 0, False: 0}
    for _ in range(150):
        a = lo + rng.uniform(0, 1, 3) * (hi - lo)
        b = a + rng.normal(0.0, 1.5, 3) * (hi - lo > 0)
        n = max(int(np.ceil(np.linalg.norm(b - a) / 0.033)), 1)
        pts = a + np.linspace(0.0, 1.0, n + 1)[:, None] * (b - a)
        want = bool(np.all(full.sample(pts) >= h_free))
        assert bool(np.all(whole.sample(pts) >= h_free)) == want
        assert early.all_free(pts, chunk=int(rng.integers(1, 40))) == want
        answers[want] += 1
    assert answers[True] > 10 and answers[False] > 10  # both answers tested
    assert early.blocks_evaluated < whole.blocks_evaluated
    assert early.counts[1] <= whole.counts[1]


def test_rows_near_are_ascending() -> None:
    """_rows_near gives the rows in row order (the block and voxel sums add their terms in it, unsorted)."""
    m = make_scene("trained_100k", n_splats=6000).map
    ix = SpatialIndex(m.with_pos_var(np.full(len(m), 0.03 ** 2, np.float32)))
    lo_all, hi_all = ix.lo_all, ix.hi_all
    rng = np.random.default_rng(4)
    buf = np.empty(ix.n_splats, np.int64)
    ns = []
    for _ in range(200):
        lo = lo_all + rng.uniform(-0.2, 1.0, 3) * (hi_all - lo_all)
        hi = lo + rng.uniform(0.0, 1.5, 3)
        R = rng.uniform(0.0, 1.0) + ix.cls_smax
        n = _rows_near(lo, hi, R, ix.cls_lo, ix.cls_cell, ix.cls_dims, ix.cls_off, ix.cell_start, buf)
        assert np.all(np.diff(buf[:n]) > 0)
        ns.append(n)
    assert max(ns) > 100  # (boxes that gather many rows, from several classes)
