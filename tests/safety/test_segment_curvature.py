"""The backup row's curvature certificate (shared.safety.curvature_kernels, .curvature; issue 31 item 3),
against the float64 brute force on a room with floaters and large flat splats:

- M bounds -lambda_min of the brute-force Hessian of h_s at points all over the capsule (any direction),
  near walls, inside floater clouds and beside the large splats, and the capsule's G bounds |grad h_s|
  there; so does the weighted bound M_w at each point's own h (at most M); a centre within the capsule
  gives none;
- the weighted bound where it pays: a segment held 5 cm off a wall, a large flat splat face-on 40 cm behind
  it (M is its curvature, its weight ~1e-4): M_w <= M / 5 and still bounds the brute-force Hessian; and
  above that splat's face, where it is the nearest and h_s is sharply concave (~1e3 1/m), M_w keeps it;
- the far part: the splats the walk leaves out (their centre beyond reach + c sqrt(A_i) + r_c of the axis)
  sum to at most exp(log_far) at points of the capsule;
- certified_samples with it: the certified lower bound is below the dense minimum of h_s on short
  stopping segments held at a surface, and it takes fewer samples than the gradient bound alone;
- the capsule serves a segment inside it (no new walk, a bound no smaller than the segment's own) and
  walks again for one outside it.
On the code before it (no shared.safety.curvature_kernels) the module fails to import.
"""

import math

import numpy as np
import pytest

from benchmarks.barrier_room import room_map, states_near
from shared.maps.splatmap import SplatMap
from shared.safety.backup_segment import certified_samples
from shared.safety.barrier import BruteForceBarrier, SafetyBarrier
from shared.safety.cbf import BACKUP_DS, BACKUP_MAX_SAMPLES, BACKUP_SKIP, BACKUP_SLACK, BACKUP_TOL
from shared.safety.curvature import CurvatureCapsules
from shared.safety.curvature_kernels import CAP_G, CAPSULE_R, H_PAD, N_THR, _segment_curvature, reach_for, weighted_m
from shared.safety.lipschitz import lipschitz_of
from tests.builders import Without

EPS, BETA, R_V, MARGIN = 0.75, 50.0, 0.15, 0.01


@pytest.fixture(scope="module")
def room():
    m = room_map(30_000, seed=3)
    return m, SafetyBarrier(m, EPS, BETA, R_V), BruteForceBarrier(m, EPS, BETA, R_V)


def _segments(m, k: int, seed: int, lo: float, hi: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Segments of length lo..hi from points 2-30 cm from a surface (a third inside floater clouds)."""
    rng = np.random.default_rng(seed)
    a = np.vstack([states_near(m, k - k // 3, seed=seed, d_lo=0.02, d_hi=0.3),
                   states_near(m, k // 3, seed=seed + 1, d_lo=0.02, d_hi=0.1, surfaces_only=False)])
    u = rng.normal(size=a.shape)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return [(a[i], a[i] + rng.uniform(lo, hi) * u[i]) for i in range(len(a))]


def _capsule_points(a: np.ndarray, b: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """k points within CAPSULE_R of the axis [a, b], its ends and surface included."""
    f = np.concatenate([[0.0, 1.0], rng.uniform(0.0, 1.0, k - 2)])
    off = rng.normal(size=(k, 3))
    off *= (CAPSULE_R * rng.uniform(0.0, 1.0, k) ** (1 / 3) / np.linalg.norm(off, axis=1))[:, None]
    off[:2] = 0.0
    return a[None, :] + f[:, None] * (b - a)[None, :] + off


def test_curvature_bounds_the_brute_force_hessian(room):
    m, fast, bf = room
    rng = np.random.default_rng(0)
    ratios, weighted = [], []
    for a, b in _segments(m, 12, seed=1, lo=0.005, hi=0.05) + _segments(m, 6, seed=2, lo=0.1, hi=0.3):
        capsules = CurvatureCapsules(fast.index, fast.c, fast.r_v, fast.beta)
        big_m, log_far, t_sums = capsules.bound(a, b, bf.h(a))
        assert big_m > BETA  # beta (1 + t^2) at least
        if not math.isfinite(big_m):
            continue
        values = [bf.evaluate(q) for q in _capsule_points(a, b, 24, rng)]
        worst = max(-float(np.linalg.eigvalsh(v.hess)[0]) for v in values)
        assert worst <= big_m, (a, b, worst, big_m)
        for v in values:  # the weighted bound at the point's own h_near (<= h_s + the far part's eps)
            s_near = math.exp(-BETA * v.h) - math.exp(log_far)
            if s_near <= 0.0:
                continue
            m_w = weighted_m(big_m, t_sums, -math.log(s_near) / BETA, BETA)
            assert m_w <= big_m
            assert -float(np.linalg.eigvalsh(v.hess)[0]) <= m_w, (a, b, v.h, m_w)
            weighted.append(m_w / big_m)
        # the capsule's gradient bound (it serves segment_gradient_bound for the segments inside it)
        g_cap = float(capsules.cap[CAP_G])
        assert max(float(np.linalg.norm(v.grad)) for v in values) <= g_cap, (a, b, g_cap)
        ratios.append(worst / big_m)
    assert len(ratios) >= 14, len(ratios)
    assert len(weighted) >= 14 * 20, len(weighted)


def test_weighted_bound_discounts_a_far_curved_splat():
    rng = np.random.default_rng(4)
    n_wall = 4000
    means = np.column_stack([rng.uniform(-0.6, 0.6, n_wall), rng.uniform(-0.6, 0.6, n_wall), np.zeros(n_wall)])
    means = np.vstack([means, [[0.0, 0.0, 0.7]]])  # the large flat splat, parallel to the wall
    scales = np.vstack([np.column_stack([np.full(n_wall, 0.015), np.full(n_wall, 0.015), np.full(n_wall, 0.002)]),
                        [[0.3, 0.3, 0.001]]])
    quats = np.tile([1.0, 0.0, 0.0, 0.0], (n_wall + 1, 1))
    m = SplatMap.from_activated(means, quats, scales, np.full(n_wall + 1, 0.9), np.full((n_wall + 1, 3), 0.5))
    fast, bf = SafetyBarrier(m, EPS, BETA, R_V), BruteForceBarrier(m, EPS, BETA, R_V)
    a, b = np.array([-0.01, 0.0, 0.27]), np.array([0.02, 0.005, 0.27])
    capsules = CurvatureCapsules(fast.index, fast.c, fast.r_v, fast.beta)
    h_hi = max(bf.h(a), bf.h(b))
    assert 0.0 < h_hi < 0.1, h_hi
    big_m, log_far, t_sums = capsules.bound(a, b, h_hi)
    assert math.isfinite(big_m)
    for q in _capsule_points(a, b, 24, rng):
        v = bf.evaluate(q)
        m_w = weighted_m(big_m, t_sums, -math.log(math.exp(-BETA * v.h) - math.exp(log_far)) / BETA, BETA)
        assert -float(np.linalg.eigvalsh(v.hess)[0]) <= m_w <= big_m / 5, (q, v.h, m_w, big_m)
    # 30 cm above the flat splat's face, across its axis: that splat is the nearest, and its s has a sharp
    # minimum there (-rho'' ~ c lambda_max / (m^2 s) ~ 1e3 1/m): the weighted bound must keep it
    a, b = np.array([-0.01, 0.0, 1.0]), np.array([0.01, 0.002, 1.0])
    h_hi = max(bf.h(a), bf.h(b))
    big_m, log_far, t_sums = capsules.bound(a, b, h_hi)
    worst = 0.0
    for q in np.vstack([_capsule_points(a, b, 24, rng), [[0.0, 0.0, 1.0]]]):
        v = bf.evaluate(q)
        m_w = weighted_m(big_m, t_sums, -math.log(math.exp(-BETA * v.h) - math.exp(log_far)) / BETA, BETA)
        concavity = -float(np.linalg.eigvalsh(v.hess)[0])
        assert concavity <= m_w <= big_m, (q, v.h, concavity, m_w, big_m)
        worst = max(worst, concavity)
    assert worst > 10 * BETA, worst  # the case it is meant to be


def test_centre_in_the_capsule_gives_no_bound(room):
    m, fast, _ = room
    mu = m.means[123].astype(np.float64)
    capsules = CurvatureCapsules(fast.index, fast.c, fast.r_v, fast.beta)
    assert capsules.bound(mu + np.array([0.0, 0.005, 0.0]), mu + np.array([0.05, 0.005, 0.0]), 0.0)[0] == math.inf


def test_far_part_is_bounded(room):
    m, fast, bf = room
    rng = np.random.default_rng(3)
    ix = fast.index
    lam = bf.covs.reshape(-1, 3, 3)
    sqrt_a = np.sqrt(np.linalg.eigvalsh(lam)[:, -1] + (0.0 if bf.pos_var is None else bf.pos_var))
    for a, b in _segments(m, 8, seed=5, lo=0.01, hi=0.2):
        for reach in (R_V + 0.05, R_V + 0.15, 0.6):  # short reaches: a bound that is not vacuous
            _, log_far, n_near, _ = _segment_curvature(*a, *b, CAPSULE_R, reach, fast.c, R_V, BETA, fast.n_splats,
                                                    *ix.grid_args(), ix.s_geo_rows, np.zeros(N_THR))
            assert n_near > 0
            ab = b - a
            t = np.clip((bf.means - a) @ ab / (ab @ ab), 0.0, 1.0)
            axis_d = np.linalg.norm(bf.means - (a[None, :] + t[:, None] * ab[None, :]), axis=1)
            far = axis_d >= reach + fast.c * sqrt_a + CAPSULE_R  # a superset of the walk's far splats
            for q in _capsule_points(a, b, 6, rng):
                s_far = float(np.exp(-BETA * bf.rho(q)[far]).sum())
                assert s_far <= math.exp(log_far), (a, b, reach, s_far, math.exp(log_far))


def test_certificate_on_short_segments_against_the_dense_reference(room):
    m, _, _ = room
    fast, twin = SafetyBarrier(m, EPS, BETA, R_V), SafetyBarrier(m, EPS, BETA, R_V)
    ref = SafetyBarrier(m, EPS, BETA, R_V, tol=1e-12)
    lip_f, lip_t = lipschitz_of(fast), lipschitz_of(twin)
    n_with = n_without = n_certified = 0
    for a, b in _segments(m, 24, seed=7, lo=0.01, hi=0.06):
        d = float(np.linalg.norm(b - a))
        vhat = (b - a) / d
        dense = ref.h_many(a + np.outer(np.linspace(0.0, 1.0, int(math.ceil(d / 2e-4)) + 1) * d, vhat))
        dense_min = float(dense.min()) - 1e-12 * max(abs(float(dense.min())), 1e-3)
        h0, h1 = (float(h) for h in fast.h_many(np.stack([a, b])))
        margin = min(h0, h1) - 0.002  # held at the margin: the rounds must certify the whole segment near it
        rest = (BACKUP_TOL, BACKUP_SKIP, BACKUP_DS, BACKUP_MAX_SAMPLES, BACKUP_SLACK)
        seg = certified_samples(fast, a, vhat, d, h0, h1, margin, lip_f, *rest, grid=True)
        gradient_only = Without(twin, "segment_rounds", "segment_curvature")  # the rounds with the gradient bound alone
        plain = certified_samples(gradient_only, a, vhat, d, h0, h1, margin, lip_t, *rest)
        for s in (seg, plain):
            assert s.lower_bound <= dense_min, (a, b, s.lower_bound, dense_min)
        n_certified += seg.certified
        n_with += seg.n_eval
        n_without += plain.n_eval
    assert n_certified >= 20, n_certified
    assert n_with < 0.7 * n_without, (n_with, n_without)


def test_capsule_serves_the_segments_inside_it(room):
    m, fast, _ = room
    a, b = _segments(m, 3, seed=11, lo=0.03, hi=0.03)[0]
    capsules = CurvatureCapsules(fast.index, fast.c, fast.r_v, fast.beta)
    big_m, log_far, t_sums = capsules.bound(a, b, 0.02)
    assert (capsules.walks, capsules.hits) == (1, 0)
    shift = np.array([0.0, 0.0, 0.6 * CAPSULE_R])
    inside = capsules.bound(a + shift, b + shift, 0.03)
    assert inside[:2] == (big_m, log_far) and np.array_equal(inside[2], t_sums)
    assert (capsules.walks, capsules.hits) == (1, 1)
    ix = fast.index
    reach = reach_for(0.02 + H_PAD, R_V, BETA, fast.n_splats)  # the capsule's
    tight, _, _, _ = _segment_curvature(*(a + shift), *(b + shift), 0.0, reach, fast.c, R_V, BETA, fast.n_splats,
                                     *ix.grid_args(), ix.s_geo_rows, np.zeros(N_THR))
    assert big_m >= tight  # the capsule's bound covers its points: the segment's own (capsule 0) is no larger
    capsules.bound(a + 3.0 * shift, b + 3.0 * shift, 0.03)  # outside: a new walk
    assert (capsules.walks, capsules.hits) == (2, 1)
    capsules.bound(a + 3.0 * shift, b + 3.0 * shift, 0.5)  # higher than the capsule was walked for: again
    assert capsules.walks == 3
