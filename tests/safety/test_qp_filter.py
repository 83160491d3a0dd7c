"""Conflict-aware QP (KKT, multipliers, fallbacks), barrier rows, and closed-loop invariance."""

import math

import numpy as np
import pytest

from shared.params import Params
from shared.safety.barrier import BruteForceBarrier, SafetyBarrier
from shared.safety.cbf import NEG_SLOPE, Row, alpha_s, alpha_s_prime, safety_row
from shared.safety.dynamics import DoubleIntegrator3D, Unicycle, nominal_input
from shared.safety.filter import SafetyFilter
from shared.safety.perception_rows import Directions, perception_rows
from shared.safety.qp import ConflictAwareQP
from tests.builders import corner_run, wall_map
from tests.numdiff import directional

LO2, HI2 = np.array([-2.0, -2.0]), np.array([2.0, 2.0])


def kkt_residuals(res, u_ref, rows, w, q):
    """Stationarity, complementarity and feasibility residuals in the paper's Lagrangian."""
    (rs, rp, re), (w_pi, w_eta) = rows, w
    lam = [res.lambda_s, res.lambda_pi, res.lambda_eta]
    stat = res.u - u_ref - res.mu_minus + res.mu_plus
    for l, r in zip(lam, rows):
        if r is not None:
            stat = stat - l * r.A
    out = {"stationarity_u": float(np.abs(stat).max())}
    deltas = [res.delta_pi, res.delta_eta]
    nus = [res.nu_pi, res.nu_eta]
    for k, (r, wk) in enumerate(((rp, w_pi), (re, w_eta))):
        if r is None:
            continue
        d, l, nu = deltas[k], lam[1 + k], nus[k]
        grad = wk if q == 1 else 2 * wk * d
        out[f"stationarity_delta{k}"] = abs(grad - l - nu)
        slack_row = float(r.A @ res.u + d - r.b)
        out[f"primal{k}"] = max(-slack_row, 0.0)
        out[f"compl{k}"] = abs(l * slack_row) + abs(nu * d)
    srow = float(rs.A @ res.u - rs.b)
    out["primal_s"] = max(-srow, 0.0)
    out["compl_s"] = abs(res.lambda_s * srow)
    return out


def test_known_answer():
    qp = ConflictAwareQP(2)
    res = qp.solve(np.array([1.0, 0.0]), Row(np.array([-1.0, 0.0]), -0.5, 0.0), LO2, HI2)
    assert res.status == "ok"
    np.testing.assert_allclose(res.u, [0.5, 0.0], atol=1e-8)
    assert res.lambda_s == pytest.approx(0.5, abs=1e-7)
    # inactive safety row: the answer is u_ref itself and lambda_s = 0
    res = qp.solve(np.array([0.2, 0.1]), Row(np.array([-1.0, 0.0]), -0.5, 0.0), LO2, HI2)
    np.testing.assert_allclose(res.u, [0.2, 0.1], atol=1e-8)
    assert res.lambda_s == pytest.approx(0.0, abs=1e-8)


def test_box_bound_multipliers():
    qp = ConflictAwareQP(2)
    res = qp.solve(np.array([5.0, -7.0]), Row(np.array([0.0, 1.0]), -10.0, 1.0), LO2, HI2)
    np.testing.assert_allclose(res.u, [2.0, -2.0], atol=1e-8)
    np.testing.assert_allclose(res.mu_plus, [3.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(res.mu_minus, [0.0, 5.0], atol=1e-6)


@pytest.mark.parametrize("q", [1, 2])
@pytest.mark.parametrize("seed", range(12))
def test_kkt_and_slack_multipliers(q, seed):
    rng = np.random.default_rng(seed)
    qp = ConflictAwareQP(2)
    u_ref = rng.normal(0, 1.5, 2)
    # a safety row that the box can meet, and perception rows that may conflict with it
    A_s = rng.normal(size=2)
    b_s = float(np.maximum(A_s * LO2, A_s * HI2).sum()) - rng.uniform(0.1, 3.0)
    rows = (Row(A_s, b_s, 0.1), Row(rng.normal(size=2), rng.normal(0, 2), 0.0),
            Row(rng.normal(size=2), rng.normal(0, 2), 0.0))
    w = (rng.uniform(0.1, 5), rng.uniform(0.1, 5))
    res = qp.solve(u_ref, rows[0], LO2, HI2, rows[1], rows[2], w_pi=w[0], w_eta=w[1], q=q)
    assert res.status == "ok"
    assert res.safety_residual >= -1e-8  # the hard row holds
    for name, r in kkt_residuals(res, u_ref, rows, w, q).items():
        assert r < 1e-6, (name, r)
    if q == 1:
        assert res.lambda_pi <= w[0] + 1e-6 and res.lambda_eta <= w[1] + 1e-6
        if res.delta_pi > 1e-6:
            assert res.lambda_pi == pytest.approx(w[0], abs=1e-6)
        if res.delta_eta > 1e-6:
            assert res.lambda_eta == pytest.approx(w[1], abs=1e-6)
    else:
        assert res.lambda_pi == pytest.approx(2 * w[0] * res.delta_pi, abs=1e-6)
        assert res.lambda_eta == pytest.approx(2 * w[1] * res.delta_eta, abs=1e-6)


def test_conflict_relaxes_perception_not_safety():
    # safety wants u0 <= -1, perception wants u0 >= 1: perception gives way by exactly the gap
    qp = ConflictAwareQP(2)
    res = qp.solve(np.zeros(2), Row(np.array([-1.0, 0.0]), 1.0, 0.0), LO2, HI2,
                   Row(np.array([1.0, 0.0]), 1.0, -0.1), None, w_pi=0.5, q=1)
    assert res.u[0] == pytest.approx(-1.0, abs=1e-7)
    assert res.delta_pi == pytest.approx(2.0, abs=1e-6)
    assert res.lambda_pi == pytest.approx(0.5, abs=1e-6)
    assert res.lambda_s == pytest.approx(1.5, abs=1e-6)  # u0 - lambda_s + lambda_pi = 0 -> -1 - 1.5 + 0.5


def test_hard_perception_row_has_no_slack():
    qp = ConflictAwareQP(2)
    res = qp.solve(np.zeros(2), Row(np.array([-1.0, 0.0]), -1.0, 0.5), LO2, HI2,
                   Row(np.array([1.0, 0.0]), 0.5, -0.1), None, hard_perception=True)
    assert res.status == "ok" and abs(res.delta_pi) < 1e-8 and res.u[0] == pytest.approx(0.5, abs=1e-7)
    # in conflict with safety, a hard perception row makes the QP fail: we must not return u_ref
    res = qp.solve(np.array([1.0, 1.0]), Row(np.array([-1.0, 0.0]), 1.0, 0.5), LO2, HI2,
                   Row(np.array([1.0, 0.0]), 1.0, -0.1), None, hard_perception=True)
    assert res.status == "solver_failed"
    assert res.safety_residual >= 0.0
    np.testing.assert_allclose(res.u[0], -2.0)


def test_infeasible_safety_returns_best_safety_input_not_u_ref():
    qp = ConflictAwareQP(3)
    A = np.array([0.5, -1.0, 0.0])
    res = qp.solve(np.ones(3), Row(A, 10.0, -0.2), -np.ones(3), np.ones(3))
    assert res.status == "safety_infeasible"
    np.testing.assert_allclose(res.u, [1.0, -1.0, 0.0])  # argmax of A u over the box
    # then a feasible tick solves normally again
    res = qp.solve(np.ones(3), Row(A, 0.0, 0.2), -np.ones(3), np.ones(3))
    assert res.status == "ok" and res.safety_residual >= -1e-9


def test_alpha_s_is_extended_class_k_with_bounded_slope():
    a, h0 = 2.0, 1e-3
    hs = np.linspace(-1, 1, 2001)
    vals = np.array([alpha_s(h, a, h0) for h in hs])
    assert alpha_s(0.0, a, h0) == 0.0 and (np.diff(vals) > 0).all()
    slopes = np.array([alpha_s_prime(h, a, h0) for h in hs])
    assert slopes.max() <= max(math.sqrt(a / (2 * h0)), NEG_SLOPE) + 1e-12
    for h in [-0.3, 1e-4, 0.2, 0.9]:
        fd = directional(lambda hh: alpha_s(hh, a, h0), h, 1.0, 1e-7)
        assert alpha_s_prime(h, a, h0) == pytest.approx(fd, rel=1e-5)
    assert alpha_s(1.0, a, 1e-12) == pytest.approx(math.sqrt(2 * a), rel=1e-5)


@pytest.mark.parametrize("form", ["hocbf", "hocbf_printed"])
def test_double_integrator_hocbf_row_is_the_derivative_of_psi1(form, wall):
    sm = wall
    prm = Params(safety_form=form, h_margin=0.0)
    bf = BruteForceBarrier(sm, prm.eps, prm.beta, prm.r_v)
    model = DoubleIntegrator3D()
    x = np.array([-0.7, 0.2, 1.0, 0.4, -0.2, 0.1])
    u = np.array([0.3, -0.5, 0.2])

    def psi1(x):
        v = bf.evaluate(x[:3])
        return v.grad @ x[3:] + alpha_s(v.h, prm.a_max, prm.alpha_h0)

    row, p1 = safety_row(model, x, bf.evaluate(x[:3]), prm)
    assert p1 == pytest.approx(psi1(x), rel=1e-12)
    dt = 1e-6
    xdot = model.f(x) + model.g(x) @ u
    dpsi = directional(psi1, x, xdot, dt)
    # row: A u >= b  <=>  dpsi/dt + gamma alpha(psi1) >= 0 (exact form)
    lhs = row.A @ u - row.b
    expected = dpsi + prm.gamma_s * alpha_s(p1, prm.a_max, prm.alpha_h0)
    if form == "hocbf":
        assert lhs == pytest.approx(expected, rel=1e-5, abs=1e-6)
    else:  # the printed form misses alpha'(h) grad h^T v
        v = bf.evaluate(x[:3])
        missing = alpha_s_prime(v.h, prm.a_max, prm.alpha_h0) * (v.grad @ x[3:])
        assert lhs + missing == pytest.approx(expected, rel=1e-5, abs=1e-6)


def test_unicycle_rows_are_lie_derivatives():
    sm = wall_map(900, 4)
    prm = Params(h_margin=0.0)
    bf = BruteForceBarrier(sm, prm.eps, prm.beta, prm.r_v)
    model = Unicycle(height=1.0)
    x = np.array([-0.8, 0.3, 0.4])
    u = np.array([0.7, -0.3])
    row, _ = safety_row(model, x, bf.evaluate(model.position(x)), prm)
    dt = 1e-6
    xdot = model.f(x) + model.g(x) @ u
    hdot = directional(lambda xx: bf.h(model.position(xx)), x, xdot, dt)
    h = bf.h(model.position(x))
    assert row.A @ u - row.b == pytest.approx(hdot + prm.gamma_s * alpha_s(h, prm.a_max, prm.alpha_h0), rel=1e-6)
    d_pi = np.array([math.cos(1.2), math.sin(1.2), 0.0])
    d_eta = np.array([math.cos(-0.4), math.sin(-0.4), 0.0])
    dirs = Directions(d_pi, d_eta, 0.7)
    rp, re = perception_rows(model, x, dirs, prm)
    for r, d, off in ((rp, d_pi, math.cos(prm.phi_max)), (re, d_eta, math.cos(prm.phi_max))):
        hfun = lambda xx, d=d, off=off: model.heading(xx) @ d - off  # noqa: E731
        hd = directional(hfun, x, xdot, dt)
        assert r.h == pytest.approx(hfun(x))
        assert r.A @ u == pytest.approx(hd, abs=1e-8)
    # Lemma 2: dh_pi/dt = omega (J eta)^T n
    assert rp.A @ u == pytest.approx(u[1] * (d_pi[1] * math.cos(x[2]) - d_pi[0] * math.sin(x[2])))


def test_model_steps_match_their_vector_fields():
    for model, x, u in [(DoubleIntegrator3D(), np.array([0.1, 0.2, 0.3, 1.0, -0.5, 0.2]), np.array([0.3, 0.1, -0.2])),
                        (Unicycle(0.5), np.array([0.1, -0.3, 0.7]), np.array([0.8, 0.4]))]:
        dt = 1e-5
        xdot = model.f(x) + model.g(x) @ u
        np.testing.assert_allclose((model.step(x, u, dt) - x) / dt, xdot, rtol=1e-4, atol=1e-4)


@pytest.mark.slow
@pytest.mark.parametrize("model_name", ["double_integrator", "unicycle"])
def test_forward_invariance_closed_loop(model_name):
    """Random starts driven into the walls: h_s >= 0 at every step, against the brute force."""
    sm = wall_map(6000, 21)
    prm = Params(beta=50.0)
    bf = BruteForceBarrier(sm, prm.eps, prm.beta, prm.r_v)
    fast = SafetyBarrier(sm, prm.eps, prm.beta, prm.r_v)
    rng = np.random.default_rng(5)
    dt = 0.02
    worst = np.inf
    n_ok = 0
    for _trial in range(8):
        if model_name == "double_integrator":
            model = DoubleIntegrator3D()
            start = np.array([rng.uniform(-2.8, -0.6), rng.uniform(-2.5, 1.2), rng.uniform(0.5, 1.5)])
            goal = np.array([rng.uniform(0.3, 2.8), rng.uniform(-2.5, 2.5), rng.uniform(0.3, 1.5)])
            x = model.state_from(start)
        else:
            model = Unicycle(height=1.0)
            start = np.array([rng.uniform(-2.8, -0.6), rng.uniform(-2.5, 1.2), 1.0])
            goal = np.array([rng.uniform(0.3, 2.8), rng.uniform(-2.5, 2.5), 1.0])
            x = model.state_from(start, heading=rng.uniform(-math.pi, math.pi))
        if bf.h(model.position(x)) <= 0.05:
            continue
        filt = SafetyFilter(model, fast, prm)
        for _ in range(300):
            res = filt.step(x, nominal_input(model, x, goal, prm))
            n_ok += res.status == "ok"
            x = model.step(x, res.u, dt)
            worst = min(worst, bf.h(model.position(x)))
    assert n_ok > 1000
    assert worst >= -1e-6, worst


def test_double_integrator_braking_row_is_the_derivative_of_h_b(wall):
    sm = wall
    prm = Params(safety_form="braking", h_margin=0.02)
    bf = BruteForceBarrier(sm, prm.eps, prm.beta, prm.r_v)
    model = DoubleIntegrator3D()
    x = np.array([-0.7, 0.2, 1.0, 0.4, -0.2, 0.1])
    u = np.array([0.3, -0.5, 0.2])

    def h_b(x):
        return bf.h(x[:3]) - prm.h_margin - (x[3:] @ x[3:]) / (2 * prm.a_max)

    row, hb = safety_row(model, x, bf.evaluate(x[:3]), prm)
    assert hb == pytest.approx(h_b(x), rel=1e-12)
    dt = 1e-6
    xdot = model.f(x) + model.g(x) @ u
    dhb = directional(h_b, x, xdot, dt)
    assert row.A @ u - row.b == pytest.approx(dhb + prm.gamma_s * alpha_s(hb, prm.a_max, prm.alpha_h0),
                                               rel=1e-6, abs=1e-7)


def test_braking_row_is_met_by_braking_wherever_h_b_is_nonnegative():
    """The reason for the form: braking at a_max always satisfies it (|grad h| <= 1)."""
    sm = wall_map(3000, 8)
    prm = Params(safety_form="braking")
    fast = SafetyBarrier(sm, prm.eps, prm.beta, prm.r_v)
    model = DoubleIntegrator3D()
    lo, hi = model.u_bounds(prm)
    rng = np.random.default_rng(2)
    checked = 0
    while checked < 300:
        p = np.array([rng.uniform(0.05, 1.0), rng.uniform(-2.5, 1.45), rng.uniform(0.05, 1.5)])
        v = rng.normal(size=3) * rng.uniform(0.01, 1.5)
        x = np.concatenate([p, v])
        bv = fast.evaluate(p)
        row, h_b = safety_row(model, x, bv, prm)
        if h_b < 0.0:
            continue
        assert np.linalg.norm(bv.grad) <= 1.0 + 1e-9
        u = -prm.a_max * v / np.linalg.norm(v)
        assert np.all(u >= lo - 1e-12) and np.all(u <= hi + 1e-12)
        assert row.A @ u >= row.b - 1e-12
        checked += 1


def test_braking_row_keeps_a_concave_corner_safe_where_the_hocbf_does_not():
    """Closed loop, h_s against the brute force at every step. The HOCBF limits only the
    approach speed, so sliding into the corner asks for more than the box gives; the
    braking-distance row limits the speed itself."""
    assert corner_run("hocbf")[0] < -0.005  # the scenario is hard: the paper's row fails it
    assert corner_run("braking")[0] >= 0.0


def test_reset_makes_a_run_independent_of_the_previous_ones():
    """The warm start carries solver-tolerance differences from run to run; after reset()
    a run is bit-identical to the same run on a new filter."""
    sm = wall_map(6000, 21)
    prm = Params(safety_form="braking", v_max=1.0, kp=5.0, kd=1.0)
    fast = SafetyBarrier(sm, prm.eps, prm.beta, prm.r_v)
    model = DoubleIntegrator3D()
    goal = np.array([-1.0, 2.5, 1.0])

    def run(filt, start):
        filt.reset()
        x, out = model.state_from(start), []
        for _ in range(150):
            x = model.step(x, filt.step(x, nominal_input(model, x, goal, prm)).u, 0.05)
            out.append(x)
        return np.array(out)

    used = SafetyFilter(model, fast, prm)
    run(used, np.array([0.5, -2.0, 0.8]))  # some history
    again = run(used, np.array([0.4, -1.5, 1.1]))
    fresh = run(SafetyFilter(model, fast, prm), np.array([0.4, -1.5, 1.1]))
    np.testing.assert_array_equal(again, fresh)
