"""The filter step's fast paths against the numpy forms they replace (issue 31: the Python part of
the default filter step): the same values, bitwise, where the fast path keeps numpy's order of
operations, and the same answer where it takes another route (the QP's guessed modes).

- short_dot / _vec_mat (cbf) and box_best / project_floats (qp_closed) on Python floats against numpy's
  dot, v @ M, np.maximum(...).sum() and the generator form of the projection;
- each model's cached constants (position_accel, u_bounds: read-only, equal to fresh ones) and its
  step and brake on floats against the numpy formulas;
- _point_row and hocbf_row against their numpy forms (copied here as the reference);
- ConflictAwareQP.solve(guess=...) against the same solve without it (proxsuite's suggestion).

On the code before these fast paths, the imports fail (short_dot, box_best, guess_modes are new).
"""

import math

import numpy as np
import pytest

from shared.params import Params
from shared.safety.barrier import BarrierValue
from shared.safety.cbf import Row, _point_row, _vec_mat, alpha_s, alpha_s_prime, hocbf_row, short_dot
from shared.safety.dynamics import ROBOTS, DoubleIntegrator3D, Drone, make_model
from shared.safety.qp import ConflictAwareQP
from shared.safety.qp_closed import box_best, guess_modes, project_floats
from shared.safety.qp_exact import SmallQP

PRM = Params()
RNG_SEEDS = range(3)


def _vectors(rng, k, n):
    return rng.normal(size=(k, n)) * 10.0 ** rng.uniform(-4, 4, size=(k, 1))


@pytest.mark.parametrize("n", [2, 3, 4, 6, 8])
def test_short_dot_is_numpys_dot(n):
    rng = np.random.default_rng(n)
    X, Y = _vectors(rng, 3000, n), _vectors(rng, 3000, n)
    for x, y in zip(X, Y, strict=True):
        assert short_dot(x.tolist(), y.tolist()) == float(x @ y) == float(x.dot(y))


@pytest.mark.parametrize("m", [2, 3, 4])
def test_vec_mat_is_numpys_product(m):
    rng = np.random.default_rng(10 + m)
    for v in _vectors(rng, 2000, 3):
        M = rng.normal(size=(3, m)) * 10.0 ** rng.uniform(-3, 3)
        assert _vec_mat(v.tolist(), M.tolist()) == (v @ M).tolist()


def _box_best_numpy(a, lo, hi):
    return float(np.maximum(a * lo, a * hi).sum())


@pytest.mark.parametrize("m", [2, 3, 4])
def test_box_best_is_numpys(m):
    rng = np.random.default_rng(20 + m)
    for _ in range(3000):
        a = rng.normal(size=m) * 10.0 ** rng.uniform(-3, 3, size=m)
        lo = -rng.uniform(0, 3, size=m)
        hi = rng.uniform(0, 3, size=m)
        assert box_best(a.tolist(), lo.tolist(), hi.tolist()) == _box_best_numpy(a, lo, hi)
    # NaN and inf as numpy: a NaN product makes the sum NaN (and the row then never reads as infeasible)
    for a in ([math.nan, 1.0, 0.0], [1.0, math.inf, -1.0], [0.0, math.inf, 1.0]):
        a = np.array(a[:m] if m <= 3 else a + [1.0])
        lo, hi = -np.ones(m), np.ones(m)
        got, ref = box_best(a.tolist(), lo.tolist(), hi.tolist()), _box_best_numpy(a, lo, hi)
        assert got == ref or (math.isnan(got) and math.isnan(ref))


def _project_reference(r, a, b_s, lo_, hi_):
    """The projection as it was (generator sums, min/max builtins)."""
    m = len(r)

    def phi(lam):
        return sum(a[i] * min(max(r[i] + lam * a[i], lo_[i]), hi_[i]) for i in range(m))

    lam = 0.0
    if phi(0.0) < b_s:
        knots = sorted({t for i in range(m) if a[i] != 0.0
                        for t in ((lo_[i] - r[i]) / a[i], (hi_[i] - r[i]) / a[i]) if t > 0.0})
        lam_lo, f_lo = 0.0, phi(0.0)
        lam = knots[-1] if knots else 0.0
        for t in knots:
            f_t = phi(t)
            if f_t >= b_s:
                lam = lam_lo + (b_s - f_lo) * (t - lam_lo) / (f_t - f_lo) if f_t > f_lo else t
                break
            lam_lo, f_lo = t, f_t
    v = [r[i] + lam * a[i] for i in range(m)]
    u = [min(max(v[i], lo_[i]), hi_[i]) for i in range(m)]
    return u, lam, [max(v[i] - hi_[i], 0.0) for i in range(m)], [max(lo_[i] - v[i], 0.0) for i in range(m)]


@pytest.mark.parametrize("m", [2, 3, 4])
def test_projection_on_floats_is_the_old_one(m):
    rng = np.random.default_rng(30 + m)
    for _ in range(3000):
        r = rng.normal(size=m) * 2.0
        a = rng.normal(size=m) * 10.0 ** rng.uniform(-2, 1)
        a[rng.uniform(size=m) < 0.2] = 0.0
        lo, hi = -rng.uniform(0.5, 3, size=m), rng.uniform(0.5, 3, size=m)
        b = float(rng.normal() * 3.0)
        args = (r.tolist(), a.tolist(), b, lo.tolist(), hi.tolist())
        assert project_floats(*args) == _project_reference(*args)


@pytest.mark.parametrize("name", list(ROBOTS))
def test_cached_model_constants_equal_fresh_ones(name):
    model = make_model(name)
    x = model.state_from(np.array([0.3, -0.2, 0.5]), 0.4)
    for prm in (PRM, Params(u_max_accel=1.5, omega_max=0.7, v_min=-0.2, v_max=0.8)):
        lo, hi = model.u_bounds(prm)
        lo2, hi2 = model.u_bounds(prm)
        assert lo is lo2 and hi is hi2  # made once per distinct bounds
        with pytest.raises(ValueError):
            lo[0] = 0.0  # read-only: a caller that writes into the shared box fails
        if name == "unicycle":
            ref = (np.array([prm.v_min, -prm.omega_max]), np.array([prm.v_max, prm.omega_max]))
        elif name == "drone":
            a, w = prm.u_max_accel, prm.omega_max
            ref = (np.array([-a, -a, -a, -w]), np.array([a, a, a, w]))
        else:
            ref = (np.full(3, -prm.u_max_accel), np.full(3, prm.u_max_accel))
        assert np.array_equal(lo, ref[0]) and np.array_equal(hi, ref[1])
    if model.position_relative_degree == 2:
        a_f, A = model.position_accel(x)
        fresh = np.eye(3) if name == "double_integrator" else np.hstack([np.eye(3), np.zeros((3, 1))])
        assert np.array_equal(a_f, np.zeros(3)) and np.array_equal(A, fresh)
        assert np.allclose(A @ A.T, np.eye(3)) == model.accel_rows_orthonormal
        with pytest.raises(ValueError):
            A[0, 0] = 2.0


@pytest.mark.parametrize("seed", RNG_SEEDS)
def test_step_and_brake_on_floats_are_the_numpy_formulas(seed):
    rng = np.random.default_rng(40 + seed)
    di, dr = DoubleIntegrator3D(), Drone()
    for _ in range(500):
        x = rng.normal(size=7) * 10.0 ** rng.uniform(-3, 1)
        u = rng.normal(size=4)
        dt = float(rng.uniform(0.001, 0.1))
        p, v = x[0:3], x[3:6]
        ref_p, ref_v = p + v * dt + 0.5 * u[:3] * dt * dt, v + u[:3] * dt
        assert np.array_equal(di.step(x[:6], u[:3], dt), np.concatenate([ref_p, ref_v]))
        psi = float(x[6]) + float(u[3]) * dt
        ref_dr = np.concatenate([ref_p, ref_v, [math.atan2(math.sin(psi), math.cos(psi))]])
        assert np.array_equal(dr.step(x, u, dt), ref_dr)
        speed = float(np.linalg.norm(v))
        lo, hi = di.u_bounds(PRM)
        ref_b = np.minimum(np.maximum(-v * min(PRM.a_max / speed, 1.0 / di.BRAKE_TAU), lo), hi)
        assert np.array_equal(di.brake(x[:6], PRM), ref_b)
        assert np.array_equal(dr.brake(x, PRM), np.concatenate([ref_b, [0.0]]))


def _point_row_numpy(model, x, f, val, h_value, speed, vhat, a, params, primary):
    """_point_row's numpy form (the reference)."""
    a_f, A_acc = model.position_accel(x)
    n = val.grad
    n_v = float(n @ vhat)
    nJ = (f * speed / (2.0 * a)) * (n + n_v * vhat)
    alpha = alpha_s(h_value - params.h_margin, params.a_max, params.alpha_h0)
    A_row = nJ @ A_acc
    b = float(-speed * n_v - nJ @ a_f - params.gamma_s * alpha)
    if (alpha >= 0.0 or not primary) and (f >= 1.0 or abs(n_v) <= 0.05):
        want = -a * vhat - a_f
        b = min(b, float(A_row @ (A_acc.T @ want)))
    return Row(A_row, b, val.h)


def _value(rng, h):
    g = rng.normal(size=3)
    H = rng.normal(size=(3, 3))
    return BarrierValue(h=h, grad=g / np.linalg.norm(g) * rng.uniform(0.5, 1.5), hess=H + H.T, rho_min=h,
                        n_evaluated=1, error_bound=0.0)


@pytest.mark.parametrize("model", [DoubleIntegrator3D(), Drone()], ids=["double_integrator", "drone"])
def test_point_row_is_the_numpy_form(model):
    rng = np.random.default_rng(50)
    a = min(PRM.a_max, PRM.u_max_accel)
    for _ in range(2000):
        x = model.state_from(rng.normal(size=3), 0.1)
        v = rng.normal(size=3) * rng.uniform(0.01, 3.0)
        x[3:6] = v
        speed = float(np.linalg.norm(v))
        vhat = v / speed
        val = _value(rng, float(rng.uniform(-0.1, 0.5)))
        if rng.uniform() < 0.3:  # near a stationary point: the relaxed row
            val.grad[:] = val.grad - (val.grad @ vhat) * vhat + 0.01 * rng.normal() * vhat
        f = 1.0 if rng.uniform() < 0.3 else float(rng.uniform(0, 1))
        h_value = float(rng.uniform(-0.1, 0.5))
        primary = bool(rng.uniform() < 0.5)
        got = _point_row(model, model.position_accel(x), f, val, h_value, speed, tuple(vhat.tolist()), a, PRM,
                         primary)
        ref = _point_row_numpy(model, x, f, val, h_value, speed, vhat, a, PRM, primary)
        assert np.array_equal(got.A, ref.A) and got.b == ref.b and got.h == ref.h


@pytest.mark.parametrize("exact", [True, False])
def test_hocbf_row_is_the_numpy_form(exact):
    rng = np.random.default_rng(60)
    model = Drone()
    for _ in range(2000):
        x = model.state_from(rng.normal(size=3), 0.2)
        x[3:6] = rng.normal(size=3) * rng.uniform(0.0, 3.0)
        bv = _value(rng, float(rng.uniform(-0.1, 0.5)))
        row, psi1 = hocbf_row(model, x, bv, PRM, exact=exact)
        # the numpy form
        a, h0, gam = PRM.a_max, PRM.alpha_h0, PRM.gamma_s
        g, pdot = bv.grad, model.position_velocity(x)
        a_f, A = model.position_accel(x)
        h = bv.h - PRM.h_margin
        lf_h = float(g @ pdot)
        psi_ref = lf_h + alpha_s(h, a, h0)
        b = -float(pdot @ bv.hess @ pdot) - float(g @ a_f) - gam * alpha_s(psi_ref, a, h0)
        if exact:
            b -= alpha_s_prime(h, a, h0) * lf_h
        assert psi1 == psi_ref and row.b == b and np.array_equal(row.A, g @ A)


def _problem(rng, m, k):
    lo, hi = -np.full(m, 2.0), np.full(m, 2.0)
    u_ref = rng.uniform(-2.5, 2.5, size=m)
    rows = []
    for _ in range(1 + k):
        A = rng.normal(size=m)
        rows.append(Row(A, float(A @ rng.uniform(-1.5, 1.5, size=m) - rng.uniform(-0.5, 0.5)), 0.1))
    return u_ref, rows, lo, hi


@pytest.mark.parametrize("m", [3, 4])
def test_guessed_modes_give_the_answer_without_proxsuite(m):
    """The second solve of filter_input (the further rows added) with the first answer as a guess: the
    same answer as the solve without it (within 1e-12, the same active set), mostly with no proxsuite."""
    rng = np.random.default_rng(70 + m)
    n_hit = n = 0
    for _ in range(300):
        u_ref, rows, lo, hi = _problem(rng, m, int(rng.integers(1, 3)))
        first = ConflictAwareQP(m, max_hard=6).solve(u_ref, rows[0], lo, hi)
        if first.status != "ok":
            continue
        plain = ConflictAwareQP(m, max_hard=6).solve(u_ref, rows[0], lo, hi, hard=rows[1:])
        guessed = ConflictAwareQP(m, max_hard=6).solve(u_ref, rows[0], lo, hi, hard=rows[1:], guess=first.u)
        assert guessed.status == plain.status
        if plain.status != "ok":
            continue
        n += 1
        n_hit += "proxsuite" not in guessed.extra
        assert np.allclose(guessed.u, plain.u, rtol=0.0, atol=1e-12)
        assert np.allclose(guessed.lambda_hard, plain.lambda_hard, rtol=0.0, atol=1e-9)
        assert abs(guessed.lambda_s - plain.lambda_s) <= 1e-9
    assert n > 100 and n_hit >= 0.6 * n  # the guess is the answer in most cases (77-85% here)


def test_guess_modes_hold_the_broken_rows():
    G = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    p = SmallQP(r=np.zeros(3), G=G, h=np.array([0.5, 1.0]), S=np.zeros((0, 3)), s=np.zeros(0), w=np.zeros(0), q=(),
                lo=-np.full(3, 2.0), hi=np.full(3, 2.0))
    u = np.array([0.5, 0.0, 2.0])  # row 0 active, row 1 broken, hi_2 active
    modes = guess_modes(p, u)
    assert modes == [((5, 6, 7), 0), ((6, 7), 0), ((7,), 0)]
