"""The default double-integrator safety row: the backup CBF (braking as the backup policy).

Checked here: the row is d/dt h_bk by finite differences (h_bk from a dense float64 reference
of the stopping segment); braking meets the row wherever h_bk >= 0, also on the real donut
where |grad h_s| > 1; a concave corner closed loop stays safe (brute force at every step)
and slides further than the braking-distance row; recovery from h_s < 0 in bounded time;
the QP's cold re-solve after a failed warm start.
"""

import math

import numpy as np
import pytest

from shared.params import Params
from shared.safety.barrier import BruteForceBarrier, SafetyBarrier
from shared.safety.cbf import NEG_SLOPE, Row, alpha_s, backup_row, safety_terms
from shared.safety.dynamics import DoubleIntegrator3D
from shared.safety.filter import SafetyFilter
from shared.safety.qp import ConflictAwareQP
from tests.builders import corner_run, wall_map
from tests.numdiff import directional

MODEL = DoubleIntegrator3D()


def h_bk_reference(barrier, x, prm, n=4001):
    """min of h_s over the braking segment, densely sampled, minus the margin."""
    a = min(prm.a_max, prm.u_max_accel)
    p, v = x[:3], x[3:]
    speed = np.linalg.norm(v)
    d = speed * speed / (2 * a)
    f = np.linspace(0.0, 1.0, n)
    pts = p + np.outer(f * d, v / speed)
    return min(barrier.h(q) for q in pts) - prm.h_margin


@pytest.mark.parametrize("case", range(6))
def test_backup_row_is_the_derivative_of_h_bk(case):
    sm = wall_map(900, 3)
    prm = Params(h_margin=0.02)
    bf = BruteForceBarrier(sm, prm.eps, prm.beta, prm.r_v)
    rng = np.random.default_rng(case)
    # approach wall x = 0 obliquely: the minimum of h on the stopping segment is at its end
    # (case even) or, moving along it and away, inside (odd)
    p = np.array([rng.uniform(0.45, 0.7), rng.uniform(-1.5, 0.5), rng.uniform(0.7, 1.3)])
    v = np.array([-rng.uniform(0.6, 1.2), rng.uniform(-0.5, 0.5), 0.1]) if case % 2 == 0 else \
        np.array([rng.uniform(-0.2, 0.0), 1.2, 0.0])
    x = np.concatenate([p, v])
    u = rng.uniform(-1.0, 1.0, 3)
    terms = backup_row(MODEL, x, bf, bf.evaluate(p), prm)
    assert terms.h_bk == pytest.approx(h_bk_reference(bf, x, prm, 801), abs=2e-4)
    dt = 1e-4
    xdot = MODEL.f(x) + MODEL.g(x) @ u
    fd = directional(lambda xx: h_bk_reference(bf, xx, prm), x, xdot, dt)
    row_rate = terms.row.A @ u - terms.row.b - prm.gamma_s * alpha_s(terms.h_bk, prm.a_max, prm.alpha_h0)
    assert row_rate == pytest.approx(fd, abs=0.02 * (1 + abs(fd)))


def _braking_meets_row(splat_map, points_fn, prm, n_states, seed):
    fast = SafetyBarrier(splat_map, prm.eps, prm.beta, prm.r_v)
    lo, hi = MODEL.u_bounds(prm)
    rng = np.random.default_rng(seed)
    checked = steep = 0
    worst = math.inf
    tries = 0
    while checked < n_states and tries < 50 * n_states:
        tries += 1
        p = points_fn(rng)
        v = rng.normal(size=3) * rng.uniform(0.05, 1.2)
        x = np.concatenate([p, v])
        bv = fast.evaluate(p)
        terms = safety_terms(MODEL, x, fast, prm, bv)
        if terms.mode != "backup" or terms.h_bk < 0.0:
            continue
        steep += np.linalg.norm(bv.grad) > 1.0
        u = -min(prm.a_max, prm.u_max_accel) * v / np.linalg.norm(v)
        assert np.all(u >= lo - 1e-12) and np.all(u <= hi + 1e-12)
        worst = min(worst, float(terms.row.A @ u - terms.row.b))
        checked += 1
    assert checked == n_states
    return worst, steep


def test_braking_meets_the_backup_row_near_walls():
    prm = Params()
    worst, _ = _braking_meets_row(
        wall_map(3000, 8), lambda r: np.array([r.uniform(0.05, 1.0), r.uniform(-2.5, 1.45), r.uniform(0.05, 1.5)]),
        prm, 300, 2)
    # met up to the sampling of the segment (exact for the continuous minimum)
    assert worst >= -2e-3


@pytest.mark.slow
def test_braking_meets_the_backup_row_on_the_donut_where_grad_h_exceeds_one():
    from shared.maps.scenes import make_scene
    try:
        scene = make_scene("donut")
    except (FileNotFoundError, ValueError) as e:  # pragma: no cover - the data folder is part of the checkout's sibling
        pytest.skip(f"donut PLY not available: {e}")
    prm = Params(eps=0.9)
    means = scene.map.means.astype(np.float64)

    def near_surface(rng):
        m = means[rng.integers(len(means))]
        d = rng.normal(size=3)
        return m + d / np.linalg.norm(d) * rng.uniform(0.25, 0.6)

    worst, steep = _braking_meets_row(scene.map, near_surface, prm, 200, 5)
    assert steep > 20  # the argument does not rest on |grad h| <= 1: many such states are checked
    assert worst >= -2e-3


def test_backup_row_keeps_a_concave_corner_safe_and_slides_where_braking_stops():
    h_backup, y_backup = corner_run("backup", 0.02)
    h_braking, y_braking = corner_run("braking", 0.02)
    h_hocbf, _ = corner_run("hocbf", 0.02)
    assert h_hocbf < 0.0  # the scenario is hard: the paper's HOCBF touches
    assert h_backup >= 0.0 and h_braking >= 0.0
    assert y_backup > y_braking + 1.0  # it slides along the wall into the corner; braking stops early


def test_recovery_from_inside_the_unsafe_set_in_bounded_time():
    """Placed at rest with h_s < 0 (a map update put it there) and a nominal input that pushes
    further in, the robot leaves {h_s < 0} within 1.5 s and does not go back."""
    sm = wall_map(3000, 4)
    prm = Params(h_margin=0.03)
    fast = SafetyBarrier(sm, prm.eps, prm.beta, prm.r_v)
    bf = BruteForceBarrier(sm, prm.eps, prm.beta, prm.r_v)
    for p0 in ([0.12, -1.0, 1.0], [0.2, 1.32, 0.8], [0.15, 1.35, 1.2]):
        x = MODEL.state_from(np.array(p0))
        assert bf.h(x[:3]) < -0.01
        filt = SafetyFilter(MODEL, fast, prm)
        u_in = np.array([-1.0, 1.0, 0.0])
        out_at = None
        dt = 0.02
        for k in range(250):
            x = MODEL.step(x, filt.step(x, u_in).u, dt)
            h = bf.h(x[:3])
            if out_at is None and h >= 0.0:
                out_at = (k + 1) * dt
            if out_at is not None:
                assert h >= -1e-3, f"back inside after recovery (h_s = {h})"
        assert out_at is not None and out_at <= 1.5, f"still inside after 5 s from {p0}"


def test_qp_resolves_cold_when_a_warm_start_fails(monkeypatch):
    qp = ConflictAwareQP(3, closed_form=False, method="proxsuite")  # proxsuite's path (not closed form, not exact)
    lo, hi = -2 * np.ones(3), 2 * np.ones(3)
    row = Row(np.array([1.0, 0.2, 0.0]), 0.3, 0.1)
    first = qp.solve(np.array([-1.0, 0.0, 0.5]), row, lo, hi)
    assert first.status == "ok"
    real = qp._solve_qp

    def failing_warm(warm, A_s, b_s, *rest):  # rest: the active further hard rows (none here)
        res, x, ok, resid = real(warm, A_s, b_s, *rest)
        return (res, x, False, resid) if warm else (res, x, ok, resid)

    monkeypatch.setattr(qp, "_solve_qp", failing_warm)
    res = qp.solve(np.array([-1.5, 0.3, 0.5]), row, lo, hi)
    assert res.status == "ok" and res.extra.get("cold_resolve")
    assert qp.n_warm_failures == 1 and qp.n_cold_rescues == 1
    # the cold answer is the QP's: u = u_ref + lambda A on the active row
    assert row.A @ res.u == pytest.approx(row.b, abs=1e-7)
    np.testing.assert_allclose(res.u, np.array([-1.5, 0.3, 0.5]) + res.lambda_s * row.A, atol=1e-6)


def test_recovery_threshold_constants_are_consistent():
    assert NEG_SLOPE > 0.0
