"""SafetyBarrier.sample_evaluate: h, grad and Hessian at the samples' tolerance (the backup row's segment
end and minima; issue 31), against the float64 brute force on a room with floaters and large flat splats:

- h_E - err <= h_s <= h_E (err = backup_segment.sample_value's), |grad - grad h_s| <= grad_error_bound
  and ||hess - hess h_s||_2 <= hess_error_bound, at points near walls and inside floater clouds, along a
  trajectory (the warm start and the trajectory cache in use) and after jumps (the cold cut);
- its h is sample_h_many's, bitwise, from the same state, and it moves the samples' warm start as
  sample_h_many does (so the rounds that follow it start where they would have);
- it sums fewer splats than evaluate where both are certified (the point of it);
- a barrier without it (BruteForceBarrier) gives evaluate's value with err 0.
"""

import numpy as np
import pytest

from benchmarks.barrier_room import room_map, states_near
from shared.safety.backup_segment import SAMPLE_FLOOR, SAMPLE_TOL, sample_value
from shared.safety.barrier import BruteForceBarrier, SafetyBarrier
from tests.builders import room_walks

EPS, BETA, R_V = 0.75, 50.0, 0.15


@pytest.fixture(scope="module")
def room():
    m = room_map(30_000, seed=3)
    return m, BruteForceBarrier(m, EPS, BETA, R_V)


def _points(m) -> np.ndarray:
    """Near walls, inside floater clouds, and short trajectories (1 cm steps) from some of them."""
    return room_walks(m, 16, 8, seed=11, walk_seed=5, steps=4, d_hi=0.4)


def test_sample_evaluate_is_certified_against_the_brute_force(room):
    m, bf = room
    fast = SafetyBarrier(m, EPS, BETA, R_V)
    worst = {"h": 0.0, "g": 0.0, "H": 0.0}
    for p in _points(m):
        val, err = sample_value(fast, p)
        ref = bf.evaluate(p)
        assert err > 0.0
        # h_E - err <= h_s <= h_E (a few ulps of slack for the brute force's own rounding)
        assert val.h - err - 1e-12 <= ref.h <= val.h + 1e-12, (p, val.h, err, ref.h)
        g_err = float(np.linalg.norm(val.grad - ref.grad))
        h_err = float(np.linalg.norm(val.hess - ref.hess, 2))
        assert g_err <= val.grad_error_bound + 1e-9, (p, g_err, val.grad_error_bound)
        assert h_err <= val.hess_error_bound + 1e-7, (p, h_err, val.hess_error_bound)
        worst["h"] = max(worst["h"], (val.h - ref.h) / err)
        worst["g"], worst["H"] = max(worst["g"], g_err), max(worst["H"], h_err)
    # the truncation is used, not vacuous: some value sits well above the exact one (within err)
    assert worst["h"] > 1e-3, worst


def test_sample_evaluate_gives_sample_h_many_bits_and_moves_its_warm_start(room):
    m, _ = room
    a = SafetyBarrier(m, EPS, BETA, R_V)
    b = SafetyBarrier.from_index(a.index, EPS, BETA, R_V)
    tol, floor, _ = a.sample_tolerance(SAMPLE_TOL, SAMPLE_FLOOR)
    pts = _points(m)
    for k, p in enumerate(pts):
        h_many = float(a.sample_h_many(p[None, :], tol=tol, h_floor=floor)[0])
        val = b.sample_evaluate(p, tol=tol, h_floor=floor)
        assert val.h == h_many, (k, val.h, h_many)
        np.testing.assert_array_equal(a._sample_hint, b._sample_hint)


def test_sample_evaluate_sums_fewer_splats_than_evaluate(room):
    m, _ = room
    fast = SafetyBarrier(m, EPS, BETA, R_V)
    loose = SafetyBarrier.from_index(fast.index, EPS, BETA, R_V)
    n_exact, n_loose = [], []
    for p in _points(m):
        n_exact.append(fast.evaluate(p).n_evaluated)
        n_loose.append(sample_value(loose, p)[0].n_evaluated)
    assert np.median(n_loose) < 0.6 * np.median(n_exact), (np.median(n_loose), np.median(n_exact))


def test_a_barrier_without_it_gives_evaluate_exactly(room):
    m, bf = room
    p = states_near(m, 1, seed=2, d_lo=0.05, d_hi=0.2)[0]
    val, err = sample_value(bf, p)
    assert err == 0.0 and val.h == bf.evaluate(p).h
