"""The backup row's samples at a looser tolerance (issue 31 item 3, shared.safety.backup_segment):
SafetyBarrier.sample_h_many to SAMPLE_TOL max(|h|, SAMPLE_FLOOR), with the certified lower values
lows = hs - err in every bound, on the surrounded room of benchmarks.barrier_room.

- a loose sample brackets h_s: lows <= the float64 brute force <= hs at points near walls and inside
  floater clouds, and the gap is the loose one (above the barrier's own 1e-9 somewhere);
- certified_samples, the numba rounds and the Python loop, against the dense reference (h_s to 1e-12
  every 1 mm of the segment): the certified lower bound is below the dense minimum, the sampled minimum
  within BACKUP_TOL (+ the slack term) of it, and the bound is the lows' own;
- the samples leave evaluate alone (and so do the end's and minima's sample_evaluate, on the samples'
  state): along closed loops of the filter every evaluate and h_many result is, bitwise, that of the
  same calls replayed on a barrier that makes no samples (on the code before, the samples moved
  evaluate's warm start and trajectory cache: this one fails there).
On the code before this change the first two fail too (no sample_h_many, no lows).
"""

import math

import numpy as np
import pytest

from benchmarks.barrier_room import room_map, states_near
from shared.params import Params
from shared.safety.backup_segment import SAMPLE_FLOOR, SAMPLE_TOL, certified_samples, lower_bounds, target_of
from shared.safety.barrier import BruteForceBarrier, SafetyBarrier
from shared.safety.cbf import BACKUP_DS, BACKUP_MAX_SAMPLES, BACKUP_SKIP, BACKUP_SLACK, BACKUP_TOL
from shared.safety.curvature_kernels import curvature_lower
from shared.safety.dynamics import DoubleIntegrator3D
from shared.safety.filter import SafetyFilter
from shared.safety.lipschitz import lipschitz_of
from shared.safety.nominal import pd_double_integrator
from tests.builders import Without

EPS, BETA, R_V = 0.75, 50.0, 0.15


@pytest.fixture(scope="module")
def room():
    return room_map(30_000, seed=9)


def _near(m, k: int, seed: int) -> np.ndarray:
    """Points 1-30 cm from a surface splat, a third of them inside floater clouds."""
    return np.vstack([states_near(m, k - k // 3, seed=seed, d_lo=0.01, d_hi=0.3),
                      states_near(m, k // 3, seed=seed + 1, d_lo=0.01, d_hi=0.1, surfaces_only=False)])


def test_a_loose_sample_brackets_the_brute_force(room):
    fast, bf = SafetyBarrier(room, EPS, BETA, R_V), BruteForceBarrier(room, EPS, BETA, R_V)
    tol, floor, scale = fast.sample_tolerance(SAMPLE_TOL, SAMPLE_FLOOR)
    assert (tol, floor) == (SAMPLE_TOL, SAMPLE_FLOOR) and scale > tol
    rng = np.random.default_rng(3)
    pts = _near(room, 60, seed=21)
    # along short walks too (the samples' warm start and cache), not only scattered points
    walks = np.vstack([p + np.outer(np.linspace(0.0, 0.3, 15), u / np.linalg.norm(u))
                       for p, u in zip(pts[:8], rng.normal(size=(8, 3)), strict=True)])
    for q in (pts, walks):
        hs = fast.sample_h_many(q, tol, floor)
        ref = bf.h_many(q)
        err = scale * np.maximum(np.abs(hs), floor)
        rounding = 1e-12 * np.maximum(np.abs(ref), 1e-3)  # the two sums' order
        assert np.all(hs - err <= ref + rounding), float(np.max(hs - err - ref))
        assert np.all(ref <= hs + rounding), float(np.max(ref - hs))
        # it is the loose tolerance: further from h_s than the barrier's own 1e-9 somewhere
        assert float(np.max((hs - ref) / np.maximum(np.abs(ref), 1e-3))) > 1e-8
    # the samples' own warm start and cache: evaluate's are not touched
    assert fast.warm_start is None and fast.cache_stats == (0, 0)


def _interval_bound(barrier, seg, p, vhat, d, h0, h1, margin, g_all) -> float:
    """min over the intervals of the bound the rounds certify: the gradient bound's, raised by the
    curvature bound's (curvature_kernels) on the intervals where the gradient's is below the target."""
    lb = lower_bounds(seg.fs, seg.lows, d, seg.lip)
    target = min(target_of(float(seg.hs.min()), margin, BACKUP_TOL, BACKUP_SLACK), margin + BACKUP_SKIP)
    if (lb < target).any():
        big_m, log_far, t_sums = barrier.segment_curvature(p, p + d * vhat, max(h0, h1))  # the capsule's: the same
        for i in np.flatnonzero(lb < target):
            lb[i] = max(lb[i], curvature_lower(seg.lows[i], seg.lows[i + 1], seg.hs[i], seg.hs[i + 1],
                                               (seg.fs[i + 1] - seg.fs[i]) * d, big_m, log_far, g_all, BETA,
                                               t_sums))
    return float(lb.min())


@pytest.mark.parametrize("margin", [0.01, 0.3])
def test_certified_samples_against_the_dense_reference(room, margin):
    fast, twin = SafetyBarrier(room, EPS, BETA, R_V), SafetyBarrier(room, EPS, BETA, R_V)
    ref = SafetyBarrier(room, EPS, BETA, R_V, tol=1e-12)
    _, floor, scale = fast.sample_tolerance(SAMPLE_TOL, SAMPLE_FLOOR)
    lip_f, lip_t = lipschitz_of(fast), lipschitz_of(twin)
    rng = np.random.default_rng(5)
    starts = _near(room, 18, seed=31)
    n_cert = n_refined = 0
    for p in starts:
        u = rng.normal(size=3)
        vhat = u / np.linalg.norm(u)
        d = float(rng.uniform(0.05, 0.6))
        dense = ref.h_many(p + np.outer(np.linspace(0.0, 1.0, int(math.ceil(d / 0.001)) + 1) * d, vhat))
        dense_min = float(dense.min()) - 1e-12 * max(abs(float(dense.min())), 1e-3)  # its own certified error
        h0, h1 = (float(h) for h in fast.h_many(np.stack([p, p + d * vhat])))
        rest = (margin, BACKUP_TOL, BACKUP_SKIP, BACKUP_DS, BACKUP_MAX_SAMPLES, BACKUP_SLACK)
        g_all = fast.segment_gradient_bound(p, p + d * vhat)  # as the rounds take it (before they walk a capsule)
        numba_seg = certified_samples(fast, p, vhat, d, h0, h1, rest[0], lip_f, *rest[1:], grid=True)
        python_seg = certified_samples(Without(twin, "segment_rounds"), p, vhat, d, h0, h1, rest[0], lip_t, *rest[1:])
        for seg in (numba_seg, python_seg):
            assert seg.lows is not None
            assert np.array_equal(seg.lows, seg.hs - scale * np.maximum(np.abs(seg.hs), floor))
            assert np.all(seg.lows < seg.hs)
            # the certificate: the certified lower bound is below the dense minimum of h_s
            assert seg.lower_bound <= dense_min, (p, vhat, d, seg.lower_bound, dense_min)
            if seg.certified:
                # it is the intervals' bound on the lows (the loose samples' error is in it): the
                # gradient bound's, or the curvature bound's where that one falls short of the target
                assert seg.lower_bound == _interval_bound(fast, seg, p, vhat, d, h0, h1, margin, g_all)
                # and the sampled minimum is no further above the dense one than the target allows
                low = float(seg.hs.min())
                assert dense_min >= min(target_of(low, margin, BACKUP_TOL, BACKUP_SLACK), margin + BACKUP_SKIP)
        assert np.array_equal(numba_seg.hs, python_seg.hs) and numba_seg.lower_bound == python_seg.lower_bound
        n_cert += numba_seg.certified
        n_refined += numba_seg.n_eval > max(int(math.ceil(d / BACKUP_DS)), 2) - 1
    assert n_cert >= 12 and n_refined >= 4, (n_cert, n_refined)


class _Recording(SafetyBarrier):
    """A SafetyBarrier that records every evaluate and h_many call (the state evaluate keeps)."""

    def __init__(self, *args, **kw) -> None:
        super().__init__(*args, **kw)
        self.calls: list[tuple[str, np.ndarray, object]] = []

    def evaluate(self, p):
        v = super().evaluate(p)
        self.calls.append(("evaluate", np.array(p, dtype=np.float64), v))
        return v

    def h_many(self, points):
        out = super().h_many(points)
        self.calls.append(("h_many", np.array(points, dtype=np.float64), out.copy()))
        return out


def test_the_samples_leave_evaluate_bitwise_alone_along_closed_loops(room):
    prm = Params()
    model = DoubleIntegrator3D()
    rec = _Recording(room, EPS, BETA, R_V)
    pts = states_near(room, 6, seed=13, d_lo=0.05, d_hi=0.3)
    n_samples = 0
    for a, b in zip(pts[:3], pts[3:], strict=True):
        filt = SafetyFilter(model, rec, prm)
        x = model.state_from(a)
        for _ in range(50):
            # h_s at the robot as a reader of the map asks it (telemetry, the safety service): the filter's
            # own takes robot_evaluate, its samples sample_evaluate, and neither may move evaluate's state
            rec.evaluate(model.position(x))
            r = filt.step(x, pd_double_integrator(x, b, prm))
            n_samples += r.info["backup_samples"]
            x = model.step(x, r.u, 1.0 / prm.control_hz)
    assert n_samples > 40 and len(rec.calls) >= 150, (n_samples, len(rec.calls))
    replay = SafetyBarrier(room, EPS, BETA, R_V)
    for kind, q, got in rec.calls:
        if kind == "h_many":
            assert np.array_equal(replay.h_many(q), got)
            continue
        v = replay.evaluate(q)
        assert (v.h, v.rho_min, v.n_evaluated, v.error_bound, v.grad_error_bound, v.hess_error_bound) == (
            got.h, got.rho_min, got.n_evaluated, got.error_bound, got.grad_error_bound, got.hess_error_bound)
        assert np.array_equal(v.grad, got.grad) and np.array_equal(v.hess, got.hess)
