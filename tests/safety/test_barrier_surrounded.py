"""The certified fast barrier when the robot is surrounded (issue 31): inside a room of many small
splats with floaters (benchmarks.barrier_room) and inside the donut x20's hole. Against the float64
brute force: h within its certified bound (<= tol relative), and the gradient and Hessian within
their certified bounds (issue 29: the certificate covers them too), at states near surfaces and
inside floater clouds; and splats far away do not raise the cost (the local count)."""

import numpy as np
import pytest

from benchmarks.barrier_room import room_map, states_near
from shared.maps.data import DONUT_PLY_NAME, missing_reason
from shared.maps.scenes import load_donut
from shared.maps.splatmap import SplatMap
from shared.safety.barrier import BruteForceBarrier, SafetyBarrier

needs_donut = pytest.mark.skipif(missing_reason(DONUT_PLY_NAME) is not None,
                                 reason=missing_reason(DONUT_PLY_NAME) or "")


@pytest.fixture(scope="module")
def room():
    return room_map(30_000, seed=2)


def _floater_states(m: SplatMap, k: int, seed: int) -> np.ndarray:
    """Points 2-8 cm from a floater (opacity < 0.3), in its cloud."""
    rng = np.random.default_rng(seed)
    fl = m.means[m.opacities < 0.3].astype(np.float64)
    d = rng.normal(size=(k, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return fl[rng.integers(0, len(fl), k)] + d * rng.uniform(0.02, 0.08, (k, 1))


def _check(m: SplatMap, pts: np.ndarray, deriv_tol: float, eps: float = 0.75, beta: float = 50.0) -> dict:
    """Every bound holds at every point; returns the largest error / bound ratios and errors."""
    bf = BruteForceBarrier(m, eps, beta, 0.15)
    fast = SafetyBarrier(m, eps, beta, 0.15, tol=1e-9, deriv_tol=deriv_tol)
    worst = {"h": 0.0, "grad": 0.0, "hess": 0.0, "grad_err": 0.0, "hess_err": 0.0, "grad_bound": 0.0}
    for k, p in enumerate(pts):
        if k % 4 == 0:
            fast.forget_warm_start()  # cold starts and warm ones
        a, b = bf.evaluate(p), fast.evaluate(p)
        e_h = abs(a.h - b.h)
        e_g = float(np.linalg.norm(a.grad - b.grad))
        e_H = float(np.linalg.norm(a.hess - b.hess, 2))
        # float64 round-off of the sums themselves (the brute force's too)
        slack_g = 1e-12 * (1.0 + np.linalg.norm(a.grad))
        slack_H = 1e-11 * (1.0 + np.linalg.norm(a.hess, 2))
        assert e_h <= b.error_bound + 1e-13 * max(1.0, abs(a.h)), (p, e_h, b.error_bound)
        assert b.error_bound <= 1e-9 * max(abs(b.h), 1e-3)
        assert e_g <= b.grad_error_bound + slack_g, (p, e_g, b.grad_error_bound)
        assert e_H <= b.hess_error_bound + slack_H, (p, e_H, b.hess_error_bound)
        assert b.rho_min == pytest.approx(a.rho_min, abs=1e-12)
        worst["h"] = max(worst["h"], e_h / max(abs(a.h), 1e-3))
        worst["grad"] = max(worst["grad"], e_g / max(b.grad_error_bound, 1e-300))
        worst["hess"] = max(worst["hess"], e_H / max(b.hess_error_bound, 1e-300))
        worst["grad_err"] = max(worst["grad_err"], e_g)
        worst["hess_err"] = max(worst["hess_err"], e_H)
        worst["grad_bound"] = max(worst["grad_bound"], b.grad_error_bound)
    return worst


@pytest.mark.parametrize("beta", [20.0, 50.0])
def test_fast_matches_brute_force_inside_a_room(room, beta):
    pts = np.vstack([states_near(room, 10, seed=int(beta), d_lo=0.2, d_hi=1.0),
                     states_near(room, 4, seed=int(beta) + 1, d_lo=0.02, d_hi=0.2),  # close, some in contact
                     _floater_states(room, 6, seed=int(beta))])
    w = _check(room, pts, deriv_tol=1e-6, beta=beta)
    assert w["h"] <= 1e-9
    # the default derivative tolerance: a small stated error
    assert w["grad_bound"] <= 1e-4


def test_loose_derivative_tolerance_makes_real_errors_within_their_bounds(room):
    """With deriv_tol 1e-3 the gradient and Hessian leave weight out: their errors are really
    there (far above round-off) and still within the certified bounds, so the check above is not
    vacuous."""
    pts = np.vstack([states_near(room, 8, seed=5), _floater_states(room, 4, seed=5)])
    w = _check(room, pts, deriv_tol=1e-3)
    assert w["grad_err"] > 1e-7 and w["hess_err"] > 1e-6
    assert w["grad"] <= 1.0 and w["hess"] <= 1.0


def test_all_terms_in_the_derivatives_when_deriv_tol_is_zero(room):
    fast = SafetyBarrier(room, 0.75, 50.0, 0.15, deriv_tol=0.0)
    v = fast.evaluate(states_near(room, 1, seed=8)[0])
    assert v.n_derivs == v.n_evaluated


def _shifted(m: SplatMap, by: np.ndarray) -> SplatMap:
    return SplatMap(means=(m.means.astype(np.float64) + by).astype(np.float32), quats=m.quats,
                    log_scales=m.log_scales, opacity_logits=m.opacity_logits, sh_dc=m.sh_dc)


def _concat(a: SplatMap, b: SplatMap) -> SplatMap:
    return SplatMap(means=np.vstack([a.means, b.means]), quats=np.vstack([a.quats, b.quats]),
                    log_scales=np.vstack([a.log_scales, b.log_scales]),
                    opacity_logits=np.concatenate([a.opacity_logits, b.opacity_logits]),
                    sh_dc=np.vstack([a.sh_dc, b.sh_dc]))


def test_splats_far_away_do_not_raise_the_cost(room):
    """Seven more rooms, 3 m apart in a 2 x 2 x 2 block (8x the splats): the states in the first
    room evaluate (nearly) the same splats. The truncated tail is bounded by the splats counted
    near p, not by all N: the old bound N_out exp(-beta cut) needed ln(8) / beta more cut, and
    13% more splats here (measured on the code before issue 31: 9,626 against 8,548)."""
    far = room
    for k in range(1, 8):
        far = _concat(far, _shifted(room, np.array([9.0 * (k % 2), 8.0 * ((k // 2) % 2), 5.7 * (k // 4)])))
    pts = states_near(room, 12, seed=11)
    one, many = SafetyBarrier(room, 0.75, 50.0, 0.15), SafetyBarrier(far, 0.75, 50.0, 0.15)
    n_one, n_many = [], []
    for p in pts:
        one.forget_warm_start()
        many.forget_warm_start()
        one.evaluate(p), many.evaluate(p)
        a, b = one.evaluate(p), many.evaluate(p)  # warm: the cut each needed, as along a trajectory
        assert abs(a.h - b.h) <= a.error_bound + b.error_bound + 1e-15
        n_one.append(a.n_evaluated)
        n_many.append(b.n_evaluated)
    assert np.sum(n_many) <= 1.04 * np.sum(n_one), (np.sum(n_many), np.sum(n_one))


@needs_donut
def test_fast_matches_brute_force_inside_the_donuts_hole():
    m = load_donut()
    rng = np.random.default_rng(4)
    pts = rng.uniform(-0.35, 0.35, (16, 3))
    pts[:, 2] *= 0.3
    w = _check(m, pts, deriv_tol=1e-6)
    assert w["h"] <= 1e-9


def _legs(m: SplatMap, seed: int, n_legs: int = 4, steps: int = 12, step: float = 0.004) -> np.ndarray:
    """Short straight legs of `step` moves (a trajectory at 200 Hz): from points near the walls
    and inside floater clouds."""
    rng = np.random.default_rng(seed)
    starts = np.vstack([states_near(m, n_legs - n_legs // 2, seed=seed, d_lo=0.05, d_hi=0.4),
                        _floater_states(m, n_legs // 2, seed=seed)])
    out = []
    for a in starts:
        u = rng.normal(size=3)
        out.append(a + np.outer(np.arange(steps) * step, u / np.linalg.norm(u)))
    return np.vstack(out)


def test_the_trajectory_cache_matches_brute_force_and_a_jump_is_not_served_from_it(room):
    """The cached candidates (issue 31 item 2: the ball of cut_c + kappa_k + delta around where the
    cache was built, reused while the robot stays within delta): h, gradient and Hessian within
    their certified bounds of the float64 brute force along legs near walls and inside floater
    clouds, and the same values as without the cache within those bounds; the cache is really
    used (hits), and a jump far away is not served from it (a stale cache would miss the splats
    near the new point: h off by centimetres); scattered points do not rebuild it."""
    bf = BruteForceBarrier(room, 0.75, 50.0, 0.15)
    cached = SafetyBarrier(room, 0.75, 50.0, 0.15, tol=1e-9, deriv_tol=1e-6)
    plain = SafetyBarrier(room, 0.75, 50.0, 0.15, tol=1e-9, deriv_tol=1e-6, cache_delta=0.0)
    pts = _legs(room, seed=3)
    # a jump from the room's middle (a high cut) to a wall ~2 m away (a lower one): the cut alone
    # would not rebuild the cache there, the distance must (a stale cache still holds some splats
    # within reach of the new point, not its nearest: measured, h off by up to 0.55 m)
    high = states_near(room, 1, seed=99, d_lo=0.8, d_hi=1.2)[0]
    lows = states_near(room, 64, seed=98, d_lo=0.03, d_hi=0.08)
    for dist in (1.6, 1.8, 2.0, 2.2):
        low = lows[np.argmin(np.abs(np.linalg.norm(lows - high, axis=1) - dist))]
        assert np.linalg.norm(low - high) > 1.5
        pts = np.vstack([pts, high, low, low + 0.004])
    for p in pts:
        a, b, c = bf.evaluate(p), cached.evaluate(p), plain.evaluate(p)
        assert abs(a.h - b.h) <= b.error_bound + 1e-13 * max(1.0, abs(a.h)), (p, a.h, b.h, b.error_bound)
        assert b.error_bound <= 1e-9 * max(abs(b.h), 1e-3)
        assert float(np.linalg.norm(a.grad - b.grad)) <= b.grad_error_bound + 1e-12 * (1.0 + np.linalg.norm(a.grad))
        e_hess = float(np.linalg.norm(a.hess - b.hess, 2))
        assert e_hess <= b.hess_error_bound + 1e-11 * (1.0 + np.linalg.norm(a.hess, 2))
        assert abs(b.h - c.h) <= b.error_bound + c.error_bound + 1e-15
        assert b.rho_min == pytest.approx(a.rho_min, abs=1e-12)
    builds, hits = cached.cache_stats
    assert hits >= len(pts) // 2 and builds >= 4, (builds, hits)
    assert plain.cache_stats == (0, 0)
    builds, hits = cached.cache_stats
    v = cached.evaluate(pts[0])  # back from far away: the plain gather, not a hit
    assert cached.cache_stats == (builds, hits)
    assert abs(v.h - bf.h(pts[0])) <= v.error_bound + 1e-13
    cached.evaluate(pts[0] + 0.004)  # a step from there: a trajectory again, rebuilt around it
    assert cached.cache_stats == (builds + 1, hits)
    scattered = SafetyBarrier(room, 0.75, 50.0, 0.15)
    scattered.h_many(states_near(room, 8, seed=12))  # points metres apart (a path's knots): no rebuilds
    assert scattered.cache_stats == (0, 0)
    # h_many along a segment from the cache, as the backup row's samples: within the bounds
    seg = pts[0] + np.outer(np.linspace(0.0, 0.05, 9), np.array([0.6, 0.0, 0.8]))
    assert np.all(np.abs(cached.h_many(seg) - bf.h_many(seg)) <= 1e-9 * np.maximum(np.abs(bf.h_many(seg)), 1e-3))
    with pytest.raises(ValueError, match="cache_delta"):
        SafetyBarrier(room, 0.75, 50.0, 0.15, cache_delta=-1.0)
