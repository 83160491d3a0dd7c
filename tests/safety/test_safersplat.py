"""SAFER-Splat baseline: barrier derivatives vs finite differences, rows, pruning, QP, fallback."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from shared.maps.splatmap import SplatMap
from shared.safety.ellipsoid import ellipsoid_distance
from shared.safety.safersplat import SaferSplatFilter, prune_rows, splat_barriers
from tests.numdiff import partials


def _ellipsoids(n, rng, thin=False):
    R = Rotation.random(n, random_state=rng).as_matrix()
    E = rng.uniform(0.2, 1.0, size=(n, 3))
    if thin:
        E[:, rng.integers(0, 3)] *= 0.05
    C = rng.normal(size=(n, 3)) * 2.0
    return C, R, E


def _h_all(p, C, R, E, r):
    return splat_barriers(p, C, R, E, r, n_iter=None).h


@pytest.mark.parametrize("where", ["outside", "inside"])
@pytest.mark.parametrize("thin", [False, True])
def test_h_matches_distance(where, thin):
    rng = np.random.default_rng(0)
    C, R, E = _ellipsoids(40, rng, thin)
    r = 0.1
    for _ in range(5):
        p = rng.normal(size=3) * 2.0
        sb = splat_barriers(p, C, R, E, r, n_iter=None)
        sd = ellipsoid_distance(p, C, R, E).signed
        np.testing.assert_allclose(sb.h, np.sign(sd) * sd * sd - r * r, atol=1e-12)
        np.testing.assert_array_equal(sb.inside, sd < 0)


@pytest.mark.parametrize("thin", [False, True])
@pytest.mark.parametrize("where", ["outside", "inside"])
def test_gradient_and_world_hessian_match_finite_differences(thin, where):
    rng = np.random.default_rng(1 + thin)
    n = 30
    C, R, E = _ellipsoids(n, rng, thin)
    r = 0.05
    # one query point per ellipsoid so every row is exercised, inside or outside
    for i in range(n):
        if where == "outside":
            p = C[i] + R[i] @ (E[i] * rng.normal(size=3) / 0.6)
            local = R[i].T @ (p - C[i])
            if ((local / E[i]) ** 2).sum() < 1.2:
                continue
        else:
            p = C[i] + R[i] @ (E[i] * rng.uniform(-0.35, 0.35, size=3))
        c1, r1, e1 = C[i:i + 1], R[i:i + 1], E[i:i + 1]
        sb = splat_barriers(p, c1, r1, e1, r, n_iter=None)
        assert sb.inside[0] == (where == "inside")
        d = 1e-6 * float(e1.min())
        g_fd = partials(lambda q, c1=c1, r1=r1, e1=e1: _h_all(q, c1, r1, e1, r)[0], p, d)
        H_fd = partials(lambda q, c1=c1, r1=r1, e1=e1: splat_barriers(q, c1, r1, e1, r, n_iter=None).grad[0], p,
                        d).T
        scale_g = max(1.0, np.abs(g_fd).max())
        np.testing.assert_allclose(sb.grad[0], g_fd, atol=1e-6 * scale_g)
        scale_h = max(1.0, np.abs(H_fd).max())
        np.testing.assert_allclose(sb.hess[0], H_fd, atol=1e-5 * scale_h)
        np.testing.assert_allclose(sb.hess[0], sb.hess[0].T, atol=1e-12 * scale_h)


def test_hessian_is_not_the_local_frame_one():
    """Guard against SAFER-Splat's bug: for a rotated ellipsoid, the world Hessian differs
    from the sorted-frame Hessian (and the world one is what FD gives, tested above)."""
    rng = np.random.default_rng(7)
    C, R, E = _ellipsoids(1, rng)
    p = C[0] + np.array([1.5, 0.7, -0.9])
    sb = splat_barriers(p, C, R, E, 0.0, n_iter=None)
    w = np.linalg.eigvalsh(sb.hess[0])
    assert not np.allclose(sb.hess[0], np.diag(np.diag(sb.hess[0])), atol=1e-3)
    assert (w >= -1e-12).all()  # squared distance outside a convex set is convex


def _map(n, rng, extent=1.5):
    means = rng.uniform(-extent, extent, size=(n, 3))
    means[:, 2] *= 0.3
    scales = np.exp(rng.normal(-2.5, 0.5, size=(n, 3)))
    return SplatMap.from_activated(means, rng.normal(size=(n, 4)), scales, np.full(n, 0.8),
                                   np.full((n, 3), 0.5))


def _free_state(smap, rng, r):
    f = SaferSplatFilter(smap, r)
    while True:
        p = rng.uniform(-1.5, 1.5, size=3) * np.array([1, 1, 0.3])
        if f.barriers(p, n_iter=None).h.min() > 0.0:
            return np.concatenate([p, rng.normal(size=3) * 0.5])


def test_rows_are_the_exponential_cbf():
    rng = np.random.default_rng(2)
    smap = _map(200, rng)
    f = SaferSplatFilter(smap, 0.05)
    x = _free_state(smap, rng, 0.05)
    A, l, sb = f.rows(x)
    v = x[3:]
    for i in rng.choice(200, 10, replace=False):
        g, H, h = sb.grad[i], sb.hess[i], sb.h[i]
        nrm = np.linalg.norm(g)
        np.testing.assert_allclose(A[i], g / nrm, atol=1e-14)
        assert l[i] == pytest.approx((-v @ H @ v - 6.0 * g @ v - 5.0 * h) / nrm, rel=1e-12, abs=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pruning_keeps_the_feasible_set(seed):
    rng = np.random.default_rng(10 + seed)
    smap = _map(500, rng)
    f = SaferSplatFilter(smap, 0.05)
    x = _free_state(smap, rng, 0.05)
    A, l, sb = f.rows(x)
    u0 = -(f.a + f.b) * x[3:]
    keep = prune_rows(A, l, u0)
    assert keep.size < A.shape[0]
    # random inputs around the binding region: full and pruned sets agree
    U = u0 + rng.normal(size=(20000, 3)) * rng.uniform(0.1, 20.0, size=(20000, 1))
    slack_full = (U @ A.T - l).min(axis=1)
    slack_kept = (U @ A[keep].T - l[keep]).min(axis=1)
    assert (slack_kept >= slack_full - 1e-12).all()  # fewer rows: never stricter
    margin = 1e-7 * (1 + np.abs(U).max(axis=1))
    clear = np.abs(slack_kept) > margin
    np.testing.assert_array_equal((slack_kept >= 0)[clear], (slack_full >= 0)[clear])


def test_prune_rows_known_answer():
    # cube |u_i| <= 1 plus redundant |u_i| <= 2 and a redundant diagonal
    A = np.vstack([np.eye(3), -np.eye(3), np.eye(3), -np.eye(3), -np.ones((1, 3)) / np.sqrt(3)])
    l = np.concatenate([-np.ones(6), -2 * np.ones(6), [-10.0]])
    keep = prune_rows(A, l, np.zeros(3))
    np.testing.assert_array_equal(keep, np.arange(6))


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_step_satisfies_every_row_and_is_the_qp_optimum(seed):
    rng = np.random.default_rng(20 + seed)
    smap = _map(400, rng)
    f = SaferSplatFilter(smap, 0.05)
    x = _free_state(smap, rng, 0.05)
    x[3:] *= 4.0  # fast: constraints bind
    u_des = rng.normal(size=3) * 5.0
    res = f.step(x, u_des)
    assert res.status == "ok"
    A, l, _ = f.rows(x)
    # every row of the FULL set holds (the pruned set has the same feasible set)
    assert (A @ res.u - l).min() >= -1e-6
    # the kept rows hold to the QP tolerance
    assert (res.info["A"] @ res.u - res.info["l"]).min() >= -1e-7
    # KKT: u = u_des + A_act^T lam, lam >= 0, via NNLS on the active rows
    act = np.flatnonzero(np.abs(res.info["A"] @ res.u - res.info["l"]) < 1e-6)
    if act.size:
        from scipy.optimize import nnls
        lam, resid = nnls(res.info["A"][act].T, res.u - u_des)
        assert resid < 1e-5
    else:
        np.testing.assert_allclose(res.u, u_des, atol=1e-6)
    assert res.h == pytest.approx(f.barriers(x[:3]).h.min())
    assert res.step_ms > 0 and res.info["n_kept"] <= res.info["n_rows"]


def test_unconstrained_step_returns_u_des():
    rng = np.random.default_rng(3)
    smap = _map(50, rng)
    f = SaferSplatFilter(smap, 0.01)
    x = np.array([10.0, 10.0, 0.0, 0.0, 0.0, 0.0])  # far away, at rest
    u_des = np.array([0.1, -0.2, 0.05])
    res = f.step(x, u_des)
    assert res.status == "ok"
    np.testing.assert_allclose(res.u, u_des, atol=1e-7)


def test_infeasible_case_brakes_and_flags():
    # robot inside two opposite thin splats, moving fast: rows ask for contradicting pushes
    means = np.array([[0.0, 0.0, 0.05], [0.0, 0.0, -0.05]])
    scales = np.array([[1.0, 1.0, 0.08], [1.0, 1.0, 0.08]])
    smap = SplatMap.from_activated(means, np.tile([1.0, 0, 0, 0], (2, 1)), scales, np.full(2, 0.9),
                                   np.full((2, 3), 0.5))
    f = SaferSplatFilter(smap, 0.1)
    x = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0])
    A, l, sb = f.rows(x)
    assert (sb.h < 0).all()
    res = f.step(x, np.array([1.0, 0.0, 0.0]))
    assert res.status in ("safety_infeasible", "solver_failed")
    np.testing.assert_allclose(res.u, [-2.0, 0.0, 0.0], atol=1e-12)  # maximal braking, not u_des
    assert res.status == "safety_infeasible"


def test_default_uses_25_bisection_halvings():
    rng = np.random.default_rng(4)
    smap = _map(100, rng)
    f = SaferSplatFilter(smap, 0.05)
    p = np.array([0.3, -0.2, 0.1])
    h25 = f.barriers(p).h
    hex_ = f.barriers(p, n_iter=None).h
    h25_direct = splat_barriers(p, f.centres, f.rotations, f.radii, 0.05, n_iter=25).h
    np.testing.assert_array_equal(h25, h25_direct)
    assert np.abs(h25 - hex_).max() < 1e-2


def test_constructor_checks():
    rng = np.random.default_rng(5)
    smap = _map(10, rng)
    with pytest.raises(ValueError, match="r_robot"):
        SaferSplatFilter(smap, -0.1)
    with pytest.raises(ValueError, match="splat_map"):
        SaferSplatFilter(smap.subset(np.zeros(10, dtype=bool)), 0.1)
