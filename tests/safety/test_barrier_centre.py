"""A state exactly at a splat's centre (|mu_i - p|^2 < CENTRE_B2): rho_i := -c sqrt(max_j Sigma_i,jj +
sigma_i^2) - r_v, the infimum over the axis directions, >= the gather's -kappa_k (shared.safety.risk).
Before, SafetyBarrier.evaluate, h_many and risk_min raised ZeroDivisionError there (so did the
filter step: a crafted sim.state crashed the controller's tick thread) and BruteForceBarrier.evaluate
returned NaN."""

import math
import warnings

import numpy as np
import pytest

from benchmarks.barrier_room import room_map
from shared.maps.splatmap import SplatMap
from shared.params import Params
from shared.safety.backup_shield import backup_value, shield
from shared.safety.barrier import BruteForceBarrier, SafetyBarrier
from shared.safety.cbf import safety_terms
from shared.safety.dynamics import DoubleIntegrator3D
from shared.safety.filter import SafetyFilter
from shared.safety.risk import CENTRE_B2, avar_coeff, splat_risk
from shared.safety.risk_tight import opacity_splat_risk, tight_splat_risk
from shared.safety.risk_tight_kernels import new_work, tight_frames, tight_rho

PRM = Params()
MODEL = DoubleIntegrator3D()
ROW = 123  # a splat of the room
OFFSETS = (0.0, 1e-13)  # at the centre: b = 0 and b = 3e-26 < CENTRE_B2


@pytest.fixture(scope="module")
def room() -> SplatMap:
    m = room_map(8000)
    rng = np.random.default_rng(5)  # a belief's extra variance on every splat: the convention's sigma_i^2
    return SplatMap(means=m.means, quats=m.quats, log_scales=m.log_scales, opacity_logits=m.opacity_logits,
                    sh_dc=m.sh_dc, pos_var=rng.uniform(0.0, 1e-4, len(m)).astype(np.float32))


@pytest.fixture(scope="module")
def bars(room: SplatMap) -> tuple[SafetyBarrier, BruteForceBarrier]:
    return SafetyBarrier(room, PRM.eps, PRM.beta, PRM.r_v), BruteForceBarrier(room, PRM.eps, PRM.beta, PRM.r_v)


def _centre(room: SplatMap, off: float) -> np.ndarray:
    return np.asarray(room.means[ROW], dtype=np.float64) + off


def test_the_risk_at_a_centre_is_the_axis_directions_infimum(room: SplatMap) -> None:
    c = avar_coeff(PRM.eps)
    cov = room.covariances[ROW].astype(np.float64)
    var = float(room.pos_var[ROW])  # type: ignore[index]
    lam_max = float(np.linalg.eigvalsh(cov)[-1])
    want = -c * math.sqrt(float(np.diag(cov).max()) + var) - PRM.r_v
    for off in OFFSETS:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # no 0/0 on the way
            rho, g, H = splat_risk(_centre(room, off), room.means, room.covariances, room.pos_var, PRM.eps, PRM.r_v)
        assert rho[ROW] == pytest.approx(want, rel=1e-14, abs=1e-15)
        assert not g[ROW].any() and not H[ROW].any() and np.isfinite(rho).all()
    # the infimum over the axis directions, and never below the infimum over every direction (lambda_max):
    # the gather's bound rho_i >= -kappa_k holds (kappa_k >= c sqrt(lambda_max + var) + r_v)
    assert want >= -c * math.sqrt(lam_max + var) - PRM.r_v
    axes = [-c * math.sqrt(cov[j, j] + var) - PRM.r_v for j in range(3)]
    assert want == pytest.approx(min(axes), rel=1e-14)
    near = [float(splat_risk(_centre(room, 0.0) - 1e-9 * e, room.means[ROW:ROW + 1], room.covariances[ROW:ROW + 1],
                             room.pos_var[ROW:ROW + 1], PRM.eps, PRM.r_v, derivatives=False)[0])  # type: ignore[index]
            for e in np.eye(3)]
    assert want == pytest.approx(min(near), abs=1e-8)  # 1e-9 m off along the best axis


def test_a_centre_beside_a_larger_splat_is_gathered() -> None:
    """A round splat B (c s_B = 1 m) with p on its centre and a splat A three times larger (another
    size class) whose rho is 5 cm lower: the fast h equals the brute force within its bound. With the
    trace (sqrt(3) c s_B), B's rho fell below -kappa_B, the cut below it, and B was neither gathered
    nor counted: the fast h read 1.6 mm high with a bound of 5e-11 (found in review; this test fails
    on that form)."""
    c = avar_coeff(PRM.eps)
    s_b = 1.0 / c
    s_a = 3.0 * s_b
    m_a = c * s_a - c * s_b - 0.05  # rho_A = rho_B (the convention) - 0.05
    far = np.random.default_rng(0).uniform(20, 30, (40, 3))
    means = np.vstack([[0.0, 0.0, 0.0], [m_a, 0.0, 0.0], far]).astype(np.float32)
    n = len(means)
    ls = np.full((n, 3), math.log(0.05), np.float32)
    ls[0], ls[1] = math.log(s_b), math.log(s_a)
    m = SplatMap(means=means, quats=np.tile(np.array([1, 0, 0, 0], np.float32), (n, 1)), log_scales=ls,
                 opacity_logits=np.full(n, 5.0, np.float32), sh_dc=np.zeros((n, 3), np.float32))
    p = m.means[0].astype(np.float64)
    brute = BruteForceBarrier(m, PRM.eps, PRM.beta, PRM.r_v)
    fast = SafetyBarrier(m, PRM.eps, PRM.beta, PRM.r_v)
    rho = brute.rho(p)
    assert rho[0] == pytest.approx(-c * s_b - PRM.r_v, rel=1e-6)  # float32 scales: the convention's value
    h_b = brute.h(p)
    v = fast.evaluate(p)
    assert v.h <= h_b + v.error_bound + 1e-12 and v.h >= h_b - 1e-9 * max(abs(h_b), 1e-3) - 1e-12
    assert v.n_evaluated >= 2  # B is in the sum
    assert fast.h_many(p[None, :])[0] == pytest.approx(h_b, rel=1e-9)
    assert fast.risk_min(p[None, :])[0] == pytest.approx(float(rho.min()), rel=1e-12)


@pytest.mark.parametrize("off", OFFSETS)
def test_fast_and_brute_force_agree_at_the_centre_within_the_certificate(bars, room: SplatMap, off: float) -> None:
    fast, brute = bars
    p = _centre(room, off)
    v, ref = fast.evaluate(p), brute.evaluate(p)  # old code: ZeroDivisionError, NaN
    for x in (v.h, *v.grad, *v.hess.ravel(), v.error_bound, ref.h, *ref.grad, *ref.hess.ravel()):
        assert math.isfinite(x)
    assert ref.h <= v.h + 1e-12 and v.h - v.error_bound <= ref.h + 1e-12
    assert v.rho_min == pytest.approx(ref.rho_min, abs=1e-14)
    # the centre's term has no derivative: left out, the bound says so (inf), the rest agree
    assert v.grad_error_bound == math.inf and v.hess_error_bound == math.inf and ref.grad_error_bound == math.inf
    np.testing.assert_allclose(v.grad, ref.grad, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(v.hess, ref.hess, rtol=1e-6, atol=1e-6)
    fresh = SafetyBarrier(room, PRM.eps, PRM.beta, PRM.r_v)
    assert fresh.h_many(np.stack([p, p, p + 1e-3]))[0] == pytest.approx(v.h, abs=2 * v.error_bound + 1e-12)
    rm = fresh.risk_min(p[None, :])[0]
    assert rm == pytest.approx(float(brute.risk_min(p[None, :])[0]), abs=1e-14)
    t, f, _ = fresh.sample_tolerance(1e-6, 1e-3)
    assert np.isfinite(fresh.sample_h_many(np.stack([p, p + 1e-3]), t, f)).all()
    fs, hs, _, _, _, g, _, _ = fresh.segment_rounds(p, np.array([1.0, 0.0, 0.0]), 0.5, v.h, v.h,
                                                    (0.1, 0.002, 0.05, 0.5, 0.25), (8, 2, 4), (0.3, 0.01, 30),
                                                    lambda level: 1.0, np.full(1, np.nan))
    assert np.isfinite(hs).all() and len(fs) == len(hs)
    assert fresh.segment_gradient_bound(p, p + 0.01) > 1e6  # a centre on (or 1e-13 m off) the segment: inf or huge


def test_next_to_the_centre_the_formula_holds_and_agrees_with_the_brute_force(bars, room: SplatMap) -> None:
    fast, brute = bars
    d = np.array([0.6, -0.48, 0.64])
    for r in (1e-11, 1e-6, 1e-3):
        p = _centre(room, 0.0) + r * d
        assert float(np.sum((room.means[ROW] - p) ** 2)) >= CENTRE_B2
        v, ref = fast.evaluate(p), brute.evaluate(p)
        assert ref.h <= v.h + 1e-12 and v.h - v.error_bound <= ref.h + 1e-12
        scale = 1.0 + float(np.abs(ref.grad).max())
        assert np.abs(v.grad - ref.grad).max() <= v.grad_error_bound + 1e-9 * scale
        assert math.isfinite(v.grad_error_bound)
    # the centre is the lowest: the convention only lowers h
    assert fast.evaluate(_centre(room, 0.0)).h <= fast.evaluate(_centre(room, 0.0) + 1e-11 * d).h


@pytest.mark.parametrize("off", OFFSETS)
def test_the_filter_step_at_a_centre_brakes_and_does_not_raise(bars, room: SplatMap, off: float) -> None:
    fast, _ = bars
    for v in (np.zeros(3), np.array([0.5, 0.0, 0.0]), np.array([0.0, -1.5, 0.3])):
        x = MODEL.state_from(_centre(room, off))
        x[3:6] = v
        res = SafetyFilter(MODEL, fast, PRM).step(x, np.array([1.0, 0.0, 0.0]))  # old code: ZeroDivisionError
        assert np.isfinite(res.u).all() and np.isfinite(res.h)
        assert res.h < 0.0 and (res.status != "ok" or res.info["safety_mode"] in ("recovery", "brake"))
        # the backup row's samples and the shield at that state
        terms = safety_terms(MODEL, x, fast, PRM)
        assert not math.isnan(terms.h_bk) and terms.h_bk < 0.0
        assert not math.isnan(backup_value(MODEL, x, fast, PRM))
        u, _, _ = shield(MODEL, x, np.array([1.0, 0.0, 0.0]), terms.h_bk, terms.h_cert, fast, PRM, 0.02)
        assert np.isfinite(u).all()


def test_the_tight_and_opacity_forms_are_finite_lower_values_at_a_centre(room: SplatMap) -> None:
    c = avar_coeff(PRM.eps)
    cov = room.covariances.astype(np.float64)
    A = cov + room.pos_var.astype(np.float64)[:, None, None] * np.eye(3)  # type: ignore[union-attr]
    lam_min = float(np.linalg.eigvalsh(A[ROW])[0])
    for off in OFFSETS:
        p = _centre(room, off)
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # old code: 0/0 (RuntimeWarning), NaN
            rho_t, g, H = tight_splat_risk(p, room.means, cov, room.pos_var, PRM.eps, PRM.r_v)
            lin = opacity_splat_risk(p, room.means, cov, room.opacities, 0.1, PRM.r_v, linearised=True)
            ex = opacity_splat_risk(p, room.means, cov, room.opacities, 0.1, PRM.r_v)
        assert np.isfinite(rho_t).all() and np.isfinite(g).all() and np.isfinite(H).all()
        assert rho_t[ROW] == pytest.approx(-c * math.sqrt(lam_min) - PRM.r_v - off * math.sqrt(3), abs=1e-12)
        assert not np.isnan(lin).any() and not np.isnan(ex).any()
        assert lin[ROW] <= ex[ROW] + 1e-12  # the linearised form stays below the exact one
        # the other rows as without the centre row
        others = np.arange(len(room)) != ROW
        ref = tight_splat_risk(p, room.means[others], cov[others], room.pos_var[others], PRM.eps, PRM.r_v,  # type: ignore[index]
                               derivatives=False)
        np.testing.assert_array_equal(rho_t[others], ref)


def test_a_closed_loop_through_a_centre_runs_on(bars, room: SplatMap) -> None:
    """The double integrator driven at 0.5 m/s straight through splat ROW's centre (a tick lands
    on it) and started on it: every tick returns a finite input; at the centre h < 0 and the
    filter does not pass the nominal input through."""
    fast, _ = bars
    filt = SafetyFilter(MODEL, fast, PRM)
    dt = 1.0 / PRM.control_hz
    mu = _centre(room, 0.0)
    x = MODEL.state_from(mu - np.array([0.5 * dt * 5, 0.0, 0.0]))
    x[3] = 0.5
    seen_centre = False
    for k in range(12):
        if k == 5:
            x[:3] = mu  # the crafted state: exactly on the centre
            seen_centre = True
        res = filt.step(x, np.array([0.0, 0.0, 0.0]))
        assert np.isfinite(res.u).all() and math.isfinite(res.h)
        if k == 5:
            assert res.h < 0.0 and (res.status != "ok" or res.info["safety_mode"] in ("recovery", "brake"))
        x = MODEL.step(x, res.u, dt)
        assert np.isfinite(x).all()
    assert seen_centre


def test_the_tight_kernel_takes_the_same_value_at_a_centre(room: SplatMap) -> None:
    cov = room.covariances[ROW:ROW + 1].astype(np.float64)
    var = room.pos_var[ROW:ROW + 1]  # type: ignore[index]
    k = avar_coeff(PRM.eps)
    R, e2 = tight_frames(cov, var, k)
    g, H, work = np.empty(3), np.empty((3, 3)), new_work()
    for off in OFFSETS:
        p = _centre(room, off)
        ref = tight_splat_risk(p, room.means[ROW:ROW + 1], cov, var, PRM.eps, PRM.r_v, derivatives=False)
        got = tight_rho(p, np.asarray(room.means[ROW], dtype=np.float64), R[0], e2[0], PRM.r_v, g, H, work, True)
        assert got == pytest.approx(float(ref[0]), abs=1e-15)  # old code: ZeroDivisionError
        assert not g.any() and not H.any()
