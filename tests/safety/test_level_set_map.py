"""The opacity-aware form run by the certified fast barrier (issue 31 item 5): on
shared.safety.risk_tight.level_set_map(map, tau, eps) the fast h_s, gradient and Hessian are
the brute-force log-sum-exp of the linearised opacity-aware risk over the ORIGINAL splats
(float64, every splat), in a surrounded room with floaters; that risk stays below its exact
ground truth, and the ground-truth map's 1-sigma ellipsoids are the level sets."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.barrier_room import room_map, states_near
from shared.maps.splatmap import SplatMap
from shared.safety.barrier import SafetyBarrier
from shared.safety.contact import GroundTruthContact
from shared.safety.risk import avar_coeff, log_sum_exp_min
from shared.safety.risk_tight import level_set_map, opacity_scale, opacity_splat_risk
from tests.numdiff import partials

BETA, EPS, R_V = 50.0, 0.75, 0.15
TAU = float(np.exp(-avar_coeff(EPS) ** 2 / 2.0))  # 0.446: an opaque splat's level set is E_c


def _h_opacity_bruteforce(p: np.ndarray, sm: SplatMap) -> float:
    rho = opacity_splat_risk(p, sm.means.astype(np.float64), sm.covariances, sm.opacities, TAU, R_V, linearised=True)
    rho = rho[np.isfinite(rho)]
    return float(log_sum_exp_min(rho, None, None, BETA)[0])


@pytest.fixture(scope="module")
def room() -> SplatMap:
    return room_map(20_000, seed=3, floater_share=0.08)


def test_the_fast_barrier_on_the_level_map_is_the_opacity_aware_risk(room):
    level = level_set_map(room, TAU, EPS)
    k = opacity_scale(room.opacities, TAU)
    assert len(level) == int(np.isfinite(k).sum()) < len(room)  # the faint splats are gone
    fast = SafetyBarrier(level, EPS, BETA, R_V, 1e-9)
    pts = np.vstack([states_near(room, 40, seed=1), states_near(room, 20, seed=2, d_lo=0.02, d_hi=0.2)])
    for p in pts:
        bv = fast.evaluate(p)
        ref = _h_opacity_bruteforce(p, room)
        # the level map stores scales in float32: a relative 1e-7 of a centimetre-sized splat
        assert abs(bv.h - ref) <= 1e-6, (p, bv.h, ref)
    for p in pts[:6]:  # its gradient against central differences of the brute force, its Hessian
        bv = fast.evaluate(p)  # against those of its own gradient
        g = partials(lambda q: _h_opacity_bruteforce(q, room), p, 1e-6)
        np.testing.assert_allclose(bv.grad, g, atol=2e-5)
        hess = partials(lambda q: fast.evaluate(q).grad, p, 1e-6)
        np.testing.assert_allclose(bv.hess, hess, atol=1e-3 * max(1.0, float(np.abs(hess).max())))


def test_the_linearised_form_is_below_its_ground_truth_and_the_ground_truth_map_is_the_level_sets(room):
    rng = np.random.default_rng(0)
    sub = room.subset(np.arange(3000))
    truth_map = level_set_map(sub, TAU)  # scales x k_i: 1-sigma ellipsoid = E_k,i
    contact = GroundTruthContact(truth_map, R_V, k_sigma=1.0)
    pts = np.vstack([states_near(sub, 30, seed=4, d_lo=0.01, d_hi=0.5), rng.uniform(0, 3, (20, 3))])
    for p in pts:
        exact = opacity_splat_risk(p, sub.means.astype(np.float64), sub.covariances, sub.opacities, TAU, R_V)
        lin = opacity_splat_risk(p, sub.means.astype(np.float64), sub.covariances, sub.opacities, TAU, R_V,
                                 linearised=True)
        fin = np.isfinite(exact)
        assert (lin[fin] <= exact[fin] + 1e-9).all()
        clear, _ = contact.clearance(p)
        assert abs(clear - float(exact[fin].min())) <= 1e-5, (p, clear, exact[fin].min())


def test_a_level_at_or_above_every_opacity_leaves_no_map():
    sm = room_map(500, seed=0)
    with pytest.raises(ValueError, match="tau"):
        level_set_map(sm, 1.0)
    assert len(level_set_map(sm, float(sm.opacities.max()))) == 0
