"""The gradient front of a pos_var update from the structure's kept lambda_min
(shared.safety.lipschitz.index_front / front_of) equals a rebuild (gradient_front on the
covariances), bitwise: the changed rows move between levels, a level whose extreme leaves is found
again; the lambda_min pass runs once per structure, not per pos_var."""

from __future__ import annotations

import numpy as np

from shared.maps.scenes import make_scene
from shared.params import Params
from shared.safety import lipschitz
from shared.safety.barrier import SafetyBarrier
from shared.safety.lipschitz import front_of, geometry_lam_min, gradient_front
from shared.safety.spatial_index import SpatialIndex

PRM = Params()


def rebuilt(ix: SpatialIndex) -> lipschitz.GradientFront:
    return gradient_front(ix.data[:, 3:9], np.asarray(ix.var, dtype=np.float64),
                          (ix.s_geo_rows * (1.0 + 1e-9)) ** 2)


def test_front_after_pos_var_updates_equals_a_rebuild() -> None:
    """Each barrier's front (computed in turn: each from the levels of the one before) is its rebuild."""
    m = make_scene("trained_100k", n_splats=20_000).map
    m = m.with_pos_var(np.full(len(m), 0.03 ** 2, np.float32))
    ix = SpatialIndex(m)
    rng = np.random.default_rng(5)
    barriers = [SafetyBarrier.from_index(ix, PRM.eps, PRM.beta, PRM.r_v, PRM.barrier_tol)]
    assert m.pos_var is not None
    lead = int(np.argmax(ix.s_geo_rows))  # the largest sqrt A: its level's (and the front's) extreme
    for big in (0.0, 0.15, 1e-4, -1.0, 0.05):  # rows raised, some to 0, tiny ones; -1: back to the first
        pv = m.pos_var.astype(np.float64)
        if big >= 0.0:
            rows = rng.choice(len(pv), 300, replace=False)
            pv[rows] = rng.uniform(0.0, big, len(rows)) ** 2
            pv[rows[:20]] = 0.0
            pv[lead] = [0.0, 0.1, 1e-6, 0.0, 0.2][len(barriers) - 1] ** 2  # the extreme leaves its level
        ix = ix.with_pos_var(pv)
        barriers.append(SafetyBarrier.from_index(ix, PRM.eps, PRM.beta, PRM.r_v, PRM.barrier_tol))
    lam = geometry_lam_min(ix.data, ix.s_geo_rows)
    fronts = []
    for b in barriers:
        got, want = front_of(b), rebuilt(b.index)
        assert got is not None and got.n_splats == len(m)
        assert np.array_equal(got.sqrt_a, want.sqrt_a) and np.array_equal(got.sqrt_b, want.sqrt_b)
        fronts.append(got)
    assert geometry_lam_min(ix.data, ix.s_geo_rows) is lam  # one lambda_min pass for the structure
    assert not np.array_equal(fronts[0].sqrt_b, fronts[1].sqrt_b)  # the updates changed the front
    other = SpatialIndex(m)  # another structure: its own lambda_min (the same numbers here)
    assert geometry_lam_min(other.data, other.s_geo_rows) is not lam
    np.testing.assert_array_equal(geometry_lam_min(other.data, other.s_geo_rows), lam)
    key = id(other.data)
    del other
    assert key not in lipschitz._GEOMETRY  # the entry goes with its structure
