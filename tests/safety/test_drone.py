"""The drone model (3D double integrator + yaw, shared/safety/dynamics.py Drone): its vector
fields against step, the perception rows as Lie derivatives (on the yaw rate only), the
backup safety row met by braking, and a closed loop with perception that stays safe."""

import math

import numpy as np
import pytest

from shared.params import Params
from shared.safety.barrier import BruteForceBarrier, SafetyBarrier
from shared.safety.cbf import safety_terms
from shared.safety.dynamics import Drone, make_model, nominal_input
from shared.safety.filter import SafetyFilter
from shared.safety.interfaces import RelativeDegree2, RobotModel
from shared.safety.perception_rows import Directions, perception_rows
from tests.builders import wall_map
from tests.numdiff import directional

MODEL = Drone()


def test_drone_satisfies_the_protocol_and_is_registered():
    assert isinstance(MODEL, RobotModel)
    assert isinstance(make_model("drone"), Drone)
    assert MODEL.position_relative_degree == 2 and (MODEL.n, MODEL.m) == (7, 4)
    assert isinstance(MODEL, RelativeDegree2)
    x = MODEL.state_from(np.array([1.0, 2.0, 3.0]), heading=0.4)
    np.testing.assert_allclose(x, [1, 2, 3, 0, 0, 0, 0.4])
    np.testing.assert_allclose(MODEL.heading(x), [math.cos(0.4), math.sin(0.4), 0.0])
    lo, hi = MODEL.u_bounds(Params(u_max_accel=1.5, omega_max=0.7))
    np.testing.assert_allclose(lo, [-1.5, -1.5, -1.5, -0.7])
    np.testing.assert_allclose(hi, [1.5, 1.5, 1.5, 0.7])


def test_drone_step_matches_its_vector_field():
    x = np.array([0.1, 0.2, 0.3, 1.0, -0.5, 0.2, 0.7])
    u = np.array([0.3, 0.1, -0.2, 0.4])
    dt = 1e-5
    xdot = MODEL.f(x) + MODEL.g(x) @ u
    np.testing.assert_allclose((MODEL.step(x, u, dt) - x) / dt, xdot, rtol=1e-4, atol=1e-4)
    # p'' = a + A u and p' agree with f + g u
    a_f, A = MODEL.position_accel(x)
    np.testing.assert_allclose(xdot[3:6], a_f + A @ u)
    np.testing.assert_allclose(xdot[0:3], MODEL.position_velocity(x))
    # the yaw is wrapped
    y = MODEL.step(np.array([0, 0, 0, 0, 0, 0, 3.1]), np.array([0, 0, 0, 1.0]), 0.1)
    assert -math.pi < y[6] <= math.pi and y[6] == pytest.approx(3.2 - 2 * math.pi)


def test_drone_perception_rows_are_lie_derivatives_on_the_yaw_rate_only():
    prm = Params()
    x = np.array([-0.8, 0.3, 1.0, 0.4, -0.2, 0.1, 0.4])
    u = np.array([0.7, -0.3, 0.2, -0.6])
    xdot = MODEL.f(x) + MODEL.g(x) @ u
    d_pi = np.array([math.cos(1.2), math.sin(1.2), 0.0])
    d_eta = np.array([math.cos(-0.4), math.sin(-0.4), 0.0])
    rp, re = perception_rows(MODEL, x, Directions(d_pi, d_eta, 0.7), prm)
    for r, d, off in ((rp, d_pi, math.cos(prm.phi_max)), (re, d_eta, math.cos(prm.phi_max))):
        hfun = lambda xx, d=d, off=off: MODEL.heading(xx) @ d - off  # noqa: E731
        assert r.h == pytest.approx(hfun(x))
        assert r.A @ u == pytest.approx(directional(hfun, x, xdot, 1e-6), abs=1e-8)
        np.testing.assert_array_equal(r.A[0:3], 0.0)  # perception does not touch the acceleration
        assert abs(r.A[3]) > 0.0


def test_braking_meets_the_drone_backup_row_near_walls():
    prm = Params()
    sm = wall_map(3000, 8)
    fast = SafetyBarrier(sm, prm.eps, prm.beta, prm.r_v)
    lo, hi = MODEL.u_bounds(prm)
    rng = np.random.default_rng(3)
    checked, worst = 0, math.inf
    for _ in range(5000):
        if checked >= 150:
            break
        p = np.array([rng.uniform(0.05, 1.0), rng.uniform(-2.5, 1.45), rng.uniform(0.05, 1.5)])
        v = rng.normal(size=3) * rng.uniform(0.05, 1.2)
        x = np.concatenate([p, v, [rng.uniform(-math.pi, math.pi)]])
        terms = safety_terms(MODEL, x, fast, prm)
        if terms.mode != "backup" or terms.h_bk < 0.0:
            continue
        assert terms.row.A.shape == (4,) and terms.row.A[3] == 0.0  # safety acts on the acceleration only
        u = np.concatenate([-min(prm.a_max, prm.u_max_accel) * v / np.linalg.norm(v), [rng.uniform(-1, 1)]])
        assert np.all(u >= lo - 1e-12) and np.all(u <= hi + 1e-12)
        worst = min(worst, float(terms.row.A @ u - terms.row.b))
        checked += 1
    assert checked == 150
    assert worst >= -2e-3
    # the model's own brake decelerates against v and holds the yaw
    x = np.array([0.5, 0.0, 1.0, 0.8, -0.3, 0.0, 1.0])
    b = MODEL.brake(x, prm)
    assert b[3] == 0.0 and float(b[0:3] @ x[3:6]) < 0.0
    np.testing.assert_allclose(MODEL.stopped(x), [0.5, 0.0, 1.0, 0, 0, 0, 1.0])


@pytest.mark.slow
def test_drone_closed_loop_with_perception_is_safe():
    """Driven into the walls with a perception row pulling the camera sideways: h_s >= 0 at
    every step (brute force), and the camera turns towards d_pi while the robot moves."""
    sm = wall_map(6000, 21)
    prm = Params(beta=50.0, w_pi=100.0, w_eta=100.0)  # the yaw moves no position: a high weight cannot deadlock
    bf = BruteForceBarrier(sm, prm.eps, prm.beta, prm.r_v)
    fast = SafetyBarrier(sm, prm.eps, prm.beta, prm.r_v)
    rng = np.random.default_rng(5)
    dt = 0.02
    worst, n_ok, turned = math.inf, 0, 0
    for _trial in range(6):
        start = np.array([rng.uniform(-2.8, -0.6), rng.uniform(-2.5, 1.2), rng.uniform(0.5, 1.5)])
        goal = np.array([rng.uniform(0.3, 2.8), rng.uniform(-2.5, 2.5), rng.uniform(0.3, 1.5)])
        x = MODEL.state_from(start, heading=0.0)
        if bf.h(MODEL.position(x)) <= 0.05:
            continue
        d_pi = np.array([0.0, 1.0, 0.0])  # look at the y = 1.5 wall
        dirs = Directions(d_pi, d_pi, 1.0)
        filt = SafetyFilter(MODEL, fast, prm)
        for _ in range(250):
            res = filt.step(x, nominal_input(MODEL, x, goal, prm), dirs)
            n_ok += res.status == "ok"
            x = MODEL.step(x, res.u, dt)
            worst = min(worst, bf.h(MODEL.position(x)))
        # h_pi < 0 at the start: the row makes it approach 0 from below (h' >= -gamma alpha(h))
        turned += float(MODEL.heading(x) @ d_pi) > math.cos(prm.phi_max) - 0.05
    assert n_ok > 1000
    assert worst >= -1e-6, worst
    assert turned >= 4  # the camera has turned to the edge of the cone around d_pi in most runs


def test_tau_acts_on_the_relative_gradient_and_the_angular_row_can_bind():
    prm = Params(tau=10.0)
    x = MODEL.state_from(np.zeros(3), heading=0.0)
    d = np.array([0.0, 1.0, 0.0])  # 90 deg away: outside the 45 deg cone
    # |grad I| = 3e4 with I = 2e5 (the scale of the Case II scenes): exp(-tau * 0.15) = 0.22, not exp(-3e5) = 0
    rp_rel, re = perception_rows(MODEL, x, Directions(d, d, 3.0e4, eig=2.0e5), prm)
    rp_abs, _ = perception_rows(MODEL, x, Directions(d, d, 3.0e4), prm)
    h = -math.cos(prm.phi_max)
    assert rp_rel.b == pytest.approx(-prm.gamma_pi * (1 + math.exp(-10.0 * 0.15)) * h)
    assert rp_abs.b == pytest.approx(-prm.gamma_pi * h)
    # h_eta < 0: the angular row asks for a turn towards d_eta (omega > 0 here)
    assert re.h == pytest.approx(h) and re.b > 0.0 and re.A[3] > 0.0
