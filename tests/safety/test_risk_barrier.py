"""AV@R closed form, barrier derivatives and the certified fast evaluator."""

import math

import numpy as np
import pytest

from shared.safety.barrier import BruteForceBarrier, SafetyBarrier
from shared.safety.risk import avar_coeff, log_sum_exp_min, splat_risk
from tests.builders import random_map, wall_map
from tests.numdiff import directional, partials


@pytest.mark.parametrize("eps", [0.6, 0.75, 0.9, 0.99])
def test_avar_closed_form_matches_monte_carlo(eps):
    rng = np.random.default_rng(3)
    m, s = 1.3, 0.2
    d = np.sort(rng.normal(m, s, 2_000_000))
    tail = d[: int(round((1 - eps) * len(d)))]  # the worst (1 - eps) of distances
    assert m - avar_coeff(eps) * s == pytest.approx(tail.mean(), abs=4e-3 * s / math.sqrt(1 - eps))


def test_avar_coefficients_and_monotonicity():
    assert avar_coeff(0.90) == pytest.approx(1.755, abs=1e-3)
    assert avar_coeff(0.75) == pytest.approx(1.271, abs=1e-3)
    eps = np.linspace(0.5, 0.99, 30)
    c = np.array([avar_coeff(e) for e in eps])
    assert (np.diff(c) > 0).all()  # higher eps -> lower AV@R -> more conservative
    sm = random_map(300, 1)
    hs = [BruteForceBarrier(sm, e, 20.0, 0.1).h(np.array([2.5, 0.0, 0.0])) for e in eps]
    assert (np.diff(hs) < 0).all()
    with pytest.raises(ValueError, match="eps"):
        avar_coeff(1.0)


def test_anisotropic_variance_is_u_sigma_u():
    sm = random_map(50, 2, pos_var=False)
    p = np.array([3.0, -0.5, 0.2])
    rho = splat_risk(p, sm.means.astype(float), sm.covariances, None, 0.8, 0.0, derivatives=False)
    w = sm.means.astype(float) - p
    u = w / np.linalg.norm(w, axis=1, keepdims=True)
    s = np.sqrt(np.einsum("ni,nij,nj->n", u, sm.covariances, u))
    np.testing.assert_allclose(rho, np.linalg.norm(w, axis=1) - avar_coeff(0.8) * s, rtol=1e-13)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rho_gradient_and_hessian_vs_finite_differences(seed):
    sm = random_map(40, seed)
    rng = np.random.default_rng(seed + 10)
    p = rng.uniform(-3, 3, 3) + np.array([5.0, 0, 0])
    args = (sm.means.astype(float), sm.covariances, sm.pos_var.astype(float), 0.85, 0.1)
    rho, grad, hess = splat_risk(p, *args)
    h = 1e-6
    for k, e in enumerate(np.eye(3)):
        rho_fd = directional(lambda q: splat_risk(q, *args)[0], p, e, h)
        grad_fd = directional(lambda q: splat_risk(q, *args)[1], p, e, h)
        np.testing.assert_allclose(grad[:, k], rho_fd, rtol=1e-6, atol=1e-8)
        np.testing.assert_allclose(hess[:, :, k], grad_fd, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("beta", [1.0, 30.0, 1e3])
def test_barrier_gradient_and_hessian_vs_finite_differences(beta):
    sm = random_map(200, 4)
    bf = BruteForceBarrier(sm, 0.75, beta, 0.05)
    p = np.array([2.7, 0.3, -0.4])
    v = bf.evaluate(p)
    h = 1e-6 if beta < 100 else 1e-7
    g_fd = partials(bf.h, p, h)
    H_fd = partials(lambda q: bf.evaluate(q).grad, p, h)
    np.testing.assert_allclose(v.grad, g_fd, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(v.hess, H_fd.T, rtol=1e-5, atol=1e-4 * max(1.0, np.abs(v.hess).max()))
    np.testing.assert_allclose(v.hess, v.hess.T, atol=1e-10)


def test_log_sum_exp_is_stable_for_any_beta():
    rho = np.array([1000.0, 1000.5, 2000.0])
    for beta in [1e-3, 1.0, 1e6]:
        h, _, _ = log_sum_exp_min(rho, None, None, beta)
        assert math.isfinite(h)
        assert rho.min() - math.log(3) / beta - 1e-9 <= h <= rho.min() + 1e-12


@pytest.mark.parametrize("beta", [5.0, 50.0, 500.0])
def test_proposition_1_bounds(beta):
    sm = random_map(500, 5)
    bf = BruteForceBarrier(sm, 0.9, beta, 0.1)
    rng = np.random.default_rng(6)
    for p in rng.uniform(-3, 3, (20, 3)):
        rho = bf.rho(p)
        h = bf.h(p)
        assert rho.min() - math.log(len(sm)) / beta - 1e-12 <= h <= rho.min() + 1e-12


@pytest.mark.parametrize("make,seed,beta", [(random_map, 7, 30.0), (random_map, 8, 200.0),
                                            (wall_map, 9, 50.0), (wall_map, 10, 100.0)])
def test_fast_barrier_matches_brute_force(make, seed, beta):
    sm = make(6000, seed)
    bf = BruteForceBarrier(sm, 0.75, beta, 0.15)
    fast = SafetyBarrier(sm, 0.75, beta, 0.15, tol=1e-9)
    rng = np.random.default_rng(seed)
    # a path that sweeps toward and along the surfaces, then random points (no warm start)
    path = np.linspace([-1.5, -2.5, 1.0], [1.0, 1.2, 0.3], 40)
    points = np.vstack([path, rng.uniform(-3, 3, (20, 3))])
    for k, p in enumerate(points):
        if k == len(path):
            fast.forget_warm_start()
        a, b = bf.evaluate(p), fast.evaluate(p)
        assert abs(a.h - b.h) <= 1e-9 * max(abs(a.h), 1e-3)
        assert abs(a.h - b.h) <= b.error_bound + 1e-14
        np.testing.assert_allclose(b.grad, a.grad, rtol=1e-8, atol=1e-9)
        np.testing.assert_allclose(b.hess, a.hess, rtol=1e-7, atol=1e-7 * max(1.0, np.abs(a.hess).max()))
        assert b.rho_min == pytest.approx(a.rho_min, abs=1e-12)
    assert b.n_evaluated <= len(sm)


def test_fast_barrier_touches_few_splats_on_a_surface_scene():
    sm = wall_map(30000, 11)
    fast = SafetyBarrier(sm, 0.75, 100.0, 0.15)
    v = fast.evaluate(np.array([-1.0, -1.0, 1.0]))
    assert v.n_evaluated < len(sm) / 5
    assert v.error_bound <= 1e-9 * max(abs(v.h), 1e-3)


def test_risk_min_is_exact():
    sm = wall_map(6000, 12)
    bf = BruteForceBarrier(sm, 0.9, 50.0, 0.2)
    fast = SafetyBarrier(sm, 0.9, 50.0, 0.2)
    pts = np.random.default_rng(13).uniform(-4, 4, (25, 3))
    np.testing.assert_allclose(fast.risk_min(pts), bf.risk_min(pts), rtol=0, atol=1e-12)


def test_pos_var_makes_the_barrier_more_conservative():
    sm = wall_map(3000, 14)
    p = np.array([-0.6, 0.0, 1.0])
    h0 = BruteForceBarrier(sm, 0.75, 50.0, 0.1).h(p)
    h1 = BruteForceBarrier(sm.with_pos_var(np.full(len(sm), 0.01, np.float32)), 0.75, 50.0, 0.1).h(p)
    assert h1 < h0 - 0.05


def test_empty_map_is_rejected():
    sm = random_map(10, 0).subset(np.zeros(10, bool))
    with pytest.raises(ValueError, match="no splats"):
        SafetyBarrier(sm, 0.75, 10.0, 0.1)
