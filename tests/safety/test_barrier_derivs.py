"""The fast barrier's vectorised derivative pass (shared.safety.barrier_rows._derivs_terms,
_derivs_sums; barrier_kernels moves the included terms to the front of idx and ew): the closed
form against shared.safety.risk.splat_risk, the sums against a plain sum, and evaluate's gradient
and Hessian against the brute force with many terms, with terms left out among them (deriv_tol
1e-3), and after the scratch buffers had to grow."""

import numpy as np
import pytest

from benchmarks.barrier_room import room_map, states_near
from shared.safety.barrier import BruteForceBarrier, SafetyBarrier
from shared.safety.barrier_rows import _derivs_sums, _derivs_terms
from shared.safety.risk import avar_coeff, splat_risk


def _random_splats(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Means, covariances (flat, needle-like and round) and position variances of n splats."""
    rng = np.random.default_rng(seed)
    means = rng.uniform(-1.0, 1.0, (n, 3))
    q, _ = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    scales = np.exp(rng.uniform(np.log(1e-3), np.log(0.5), (n, 3)))
    covs = np.einsum("nij,nj,nkj->nik", q, scales ** 2, q)
    var = rng.uniform(0.0, 1e-4, n) * (rng.uniform(size=n) < 0.5)
    return means, covs, var


def _terms(p: np.ndarray, means: np.ndarray, covs: np.ndarray, var: np.ndarray, c: float) -> np.ndarray:
    w = means - p
    return np.array([_derivs_terms(w[i, 0], w[i, 1], w[i, 2], covs[i, 0, 0], covs[i, 0, 1], covs[i, 0, 2],
                                   covs[i, 1, 1], covs[i, 1, 2], covs[i, 2, 2], var[i], c) for i in range(len(w))])


UPPER = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


def test_closed_form_matches_splat_risk():
    means, covs, var = _random_splats(400, seed=1)
    p = np.array([0.1, -0.2, 0.05])
    c = avar_coeff(0.75)
    _, g, H = splat_risk(p, means, covs, var, 0.75, 0.15)
    t = _terms(p, means, covs, var, c)
    np.testing.assert_allclose(t[:, :3], g, rtol=1e-11, atol=1e-12)
    H_up = np.stack([H[:, a, b] for a, b in UPPER], axis=1)
    scale = np.abs(H).reshape(len(H), -1).max(axis=1, keepdims=True)
    assert np.all(np.abs(t[:, 3:] - H_up) <= 1e-11 * scale)


@pytest.mark.parametrize("n", [1, 3, 4, 5, 301])
def test_sums_equal_a_plain_sum(n):
    """Any n (the vectorised loop's remainder too), rows in any order, some weights 0."""
    means, covs, var = _random_splats(n + 7, seed=n)
    data = np.concatenate([means, np.stack([covs[:, a, b] for a, b in UPPER], axis=1)], axis=1)
    rows = np.random.default_rng(n).permutation(n + 7)[:n].astype(np.int64)
    p = np.array([0.3, 0.2, -0.1])
    c = avar_coeff(0.9)
    rng = np.random.default_rng(7)
    e = rng.uniform(0.0, 1.0, n) * (rng.uniform(size=n) < 0.8)
    got = np.array(_derivs_sums(c, rows, e, data, var, *p))
    t = _terms(p, means[rows], covs[rows], var[rows], c)
    g = t[:, :3]
    want = np.concatenate([e @ g, e @ t[:, 3:], [e @ (g[:, a] * g[:, b]) for a, b in UPPER]])
    mag = np.concatenate([e @ np.abs(g), e @ np.abs(t[:, 3:]), [e @ np.abs(g[:, a] * g[:, b]) for a, b in UPPER]])
    assert np.all(np.abs(got - want) <= 1e-13 * mag + 1e-300)


@pytest.fixture(scope="module")
def room():
    return room_map(30_000, seed=4)


@pytest.mark.parametrize("deriv_tol", [1e-9, 1e-3])
def test_evaluate_with_many_terms_within_its_bounds(room, deriv_tol):
    """States with hundreds of derivative terms; deriv_tol 1e-3 leaves terms out among them (the
    kept ones move to the front of the scratch). Gradient and Hessian within their certified bounds
    against the float64 brute force (plus the sums' round-off)."""
    bf = BruteForceBarrier(room, 0.75, 50.0, 0.15)
    fast = SafetyBarrier(room, 0.75, 50.0, 0.15, tol=1e-9, deriv_tol=deriv_tol)
    pts = states_near(room, 24, seed=3, d_lo=0.05, d_hi=0.6)
    many = 0
    for p in pts:
        a, b = bf.evaluate(p), fast.evaluate(p)
        many += b.n_derivs > (200 if deriv_tol < 1e-6 else 100)
        assert abs(a.h - b.h) <= b.error_bound + 1e-13 * max(1.0, abs(a.h))
        assert np.linalg.norm(a.grad - b.grad) <= b.grad_error_bound + 1e-12 * (1.0 + np.linalg.norm(a.grad))
        assert np.linalg.norm(a.hess - b.hess, 2) <= b.hess_error_bound + 1e-11 * (1.0 + np.linalg.norm(a.hess, 2))
        if deriv_tol > 1e-6:
            assert b.n_derivs < b.n_evaluated  # terms really were left out
    assert many >= (len(pts) // 2 if deriv_tol < 1e-6 else 3)


def test_a_short_scratch_grows_and_gives_the_same_values(room):
    """Scratch buffers too small (idx, rho, ew of 8) are grown, and the values are bitwise those of
    a barrier that never had to grow."""
    pts = states_near(room, 6, seed=9, d_lo=0.05, d_hi=0.6)
    ref = SafetyBarrier(room, 0.75, 50.0, 0.15)
    short = SafetyBarrier(room, 0.75, 50.0, 0.15)
    sc = short._scratch
    sc.idx, sc.rho, sc.ew = np.empty(8, np.int64), np.empty(8), np.empty(8)
    for p in pts:
        ref.forget_warm_start()  # no warm start: both from the cold cut
        short.forget_warm_start()
        a, b = ref.evaluate(p), short.evaluate(p)
        assert (a.h, a.error_bound, a.n_evaluated, a.n_derivs) == (b.h, b.error_bound, b.n_evaluated, b.n_derivs)
        np.testing.assert_array_equal(a.grad, b.grad)
        np.testing.assert_array_equal(a.hess, b.hess)
    assert len(sc.ew) > 8
