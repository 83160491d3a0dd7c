"""The certified fast barrier against the brute force on a real trained map (the donut x20)
and on a trained-like stand-in: heavy-tailed splat sizes, where one global cut-off bound
would scan everything."""

import numpy as np
import pytest

from shared.maps.data import DONUT_PLY_NAME, missing_reason
from shared.maps.scenes import load_donut, make_scene
from shared.safety.barrier import BruteForceBarrier, SafetyBarrier
from shared.safety.spatial_index import SpatialIndex

needs_donut = pytest.mark.skipif(missing_reason(DONUT_PLY_NAME) is not None,
                                 reason=missing_reason(DONUT_PLY_NAME) or "")


@pytest.fixture(scope="module")
def donut():
    return load_donut()


@pytest.fixture(scope="module")
def trained():
    """A 60K-splat piece of trained_100k (the same statistics; a quicker brute force)."""
    m = make_scene("trained_100k").map
    return m.subset(np.arange(len(m)) < 60_000)


def _points(m, n_near, n_far, seed):
    """Points 0.05-0.4 m from the nearest centre (near the surface, some inside the
    inflated robot) and 0.4-1.5 m from it (far)."""
    from scipy.spatial import cKDTree
    rng = np.random.default_rng(seed)
    mu = m.means.astype(np.float64)
    tree = cKDTree(mu)
    lo, hi = mu.min(axis=0) - 1.0, mu.max(axis=0) + 1.0
    near, far = [], []
    while len(near) < n_near or len(far) < n_far:
        q = rng.uniform(lo, hi, (256, 3))
        d, _ = tree.query(q)
        near += list(q[(d > 0.05) & (d < 0.4)])
        far += list(q[(d >= 0.4) & (d < 1.5)])
    return np.array(near[:n_near]), np.array(far[:n_far])


def _check(m, eps, beta, seed, n_near=10, n_far=6):
    bf = BruteForceBarrier(m, eps, beta, 0.15)
    fast = SafetyBarrier(m, eps, beta, 0.15, tol=1e-9)
    near, far = _points(m, n_near, n_far, seed)
    worst = 0.0
    for k, p in enumerate(np.vstack([near, far])):
        if k % 3 == 0:
            fast.forget_warm_start()  # some cold starts, some warm (from the previous point)
        a, b = bf.evaluate(p), fast.evaluate(p)
        err = abs(a.h - b.h)
        # the certified bound holds, and it meets the 1e-9 relative target
        assert err <= b.error_bound + 1e-13 * max(1.0, abs(a.h)), (p, err, b.error_bound)
        assert b.error_bound <= 1e-9 * max(abs(b.h), 1e-3)
        assert b.h >= a.h - 1e-12  # truncation can only raise h
        np.testing.assert_allclose(b.grad, a.grad, rtol=1e-7, atol=1e-8 * max(1.0, np.abs(a.grad).max()))
        np.testing.assert_allclose(b.hess, a.hess, rtol=1e-6, atol=1e-7 * max(1.0, np.abs(a.hess).max()))
        assert b.rho_min == pytest.approx(a.rho_min, abs=1e-12)
        assert b.n_evaluated <= len(m)  # at beta 20 a 4 m map can be within the cut everywhere
        worst = max(worst, err / max(abs(a.h), 1e-3))
    pts = np.vstack([near, far])
    np.testing.assert_allclose(fast.risk_min(pts), bf.risk_min(pts), rtol=0, atol=1e-12)
    return worst


@needs_donut
@pytest.mark.parametrize("eps", [0.75, 0.9])
@pytest.mark.parametrize("beta", [20.0, 50.0])
def test_fast_matches_brute_force_on_the_donut(donut, eps, beta):
    assert _check(donut, eps, beta, seed=int(beta + 100 * eps)) <= 1e-9


@pytest.mark.parametrize("eps", [0.75, 0.9])
@pytest.mark.parametrize("beta", [20.0, 50.0])
def test_fast_matches_brute_force_on_a_trained_like_scene(trained, eps, beta):
    assert _check(trained, eps, beta, seed=int(3 * beta + 10 * eps), n_near=6, n_far=4) <= 1e-9


@needs_donut
def test_the_bound_is_tight_enough_to_fail(donut):
    """With a loose tolerance the truncation error is really there, and it is still within
    the certified bound: the check above is not vacuous."""
    bf = BruteForceBarrier(donut, 0.9, 20.0, 0.15)
    fast = SafetyBarrier(donut, 0.9, 20.0, 0.15, tol=1e-3)
    near, _ = _points(donut, 6, 0, seed=5)
    errs = []
    for p in near:
        a, b = bf.evaluate(p), fast.evaluate(p)
        errs.append(abs(a.h - b.h))
        assert abs(a.h - b.h) <= b.error_bound + 1e-13
    assert max(errs) > 1e-9  # the cut really drops mass at this tolerance
    fast_tight = SafetyBarrier(donut, 0.9, 20.0, 0.15, tol=1e-9)
    assert fast_tight.evaluate(near[0]).n_evaluated > fast.evaluate(near[0]).n_evaluated


@needs_donut
def test_size_classes_keep_large_splats_from_inflating_the_cut(donut):
    ix = SpatialIndex(donut)
    assert ix.n_classes >= 5
    assert ix.cls_count.sum() == len(donut)
    assert ix.nbytes > 0
    smax = np.sqrt(donut.scales.max(axis=1) ** 2)
    # each class's kappa bounds its splats and the bins are factor-2 wide
    rows = ix.order
    start = 0
    for k, n in enumerate(ix.cls_count):
        s = smax[rows[start:start + n]]
        assert s.max() <= ix.cls_smax[k] + 1e-12 and s.max() <= 2.0 * s.min() + 1e-12
        start += n
    fast = SafetyBarrier.from_index(ix, 0.9, 50.0, 0.15)
    near, _ = _points(donut, 20, 0, seed=9)
    touched = [fast.evaluate(p).n_evaluated for p in near]
    assert np.median(touched) < len(donut) / 4  # the global-kappa evaluator touched nearly all


def test_risk_min_batch_far_and_inside():
    m = make_scene("tiny").map
    bf = BruteForceBarrier(m, 0.9, 50.0, 0.2)
    fast = SafetyBarrier(m, 0.9, 50.0, 0.2)
    rng = np.random.default_rng(1)
    pts = np.vstack([rng.uniform(-20, 20, (20, 3)), m.means[:30].astype(np.float64) + 1e-3,
                     rng.uniform(-1, 1, (50, 3))])
    np.testing.assert_allclose(fast.risk_min(pts), bf.risk_min(pts), rtol=0, atol=1e-12)
    assert fast.risk_min(pts[0]).shape == (1,)


def _segments(m, seed):
    """Points as the backup row samples them: runs of 5 cm steps along straight segments near the
    surface (warm starts), with jumps between the runs (cold cuts)."""
    rng = np.random.default_rng(seed)
    near, _ = _points(m, 6, 0, seed)
    runs = []
    for p in near:
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        runs.append(p + np.outer(np.arange(12) * 0.05, d))
    return np.vstack(runs)


@needs_donut
def test_h_many_equals_h_called_point_by_point(donut):
    """SafetyBarrier.h_many (one kernel call for the backup row's samples) gives exactly, bit for
    bit, what h() point by point gives: the same warm starts and cold cuts, in order, and it
    leaves the same warm-start hint behind; also when the scratch buffers must grow midway."""
    pts = _segments(donut, 5)
    one, many = SafetyBarrier(donut, 0.75, 50.0, 0.15), SafetyBarrier(donut, 0.75, 50.0, 0.15)
    expected = np.array([one.h(p) for p in pts])
    got = many.h_many(pts)
    assert np.array_equal(got, expected)
    assert many.warm_start == one.warm_start
    # tiny scratch buffers: the batch stops where a point needs more, grows them, goes on
    small = SafetyBarrier(donut, 0.75, 50.0, 0.15)
    small._scratch.idx, small._scratch.rho = np.empty(8, np.int64), np.empty(8, np.float64)
    assert np.array_equal(small.h_many(pts), expected) and len(small._scratch.idx) > 8
    # from a warm hint (the barrier evaluated just before, as the backup row does at the segment's end)
    one.evaluate(pts[3]), many.evaluate(pts[3])
    assert np.array_equal(many.h_many(pts[4:9]), np.array([one.h(p) for p in pts[4:9]]))
    assert many.h_many(np.empty((0, 3))).shape == (0,)


def test_warm_up_compiles_every_per_state_kernel_and_keeps_the_hint():
    """In a fresh interpreter, warm_up leaves every kernel of the per-state path compiled (so a
    service that calls it before announcing never compiles on its first near-surface state) and
    the warm-start hint as it was."""
    import subprocess
    import sys

    code = (
        "from shared.safety import barrier_kernels as K\n"
        "from shared.safety.barrier import SafetyBarrier\n"
        "from tests.builders import wall_map\n"
        "b = SafetyBarrier(wall_map(600, 0), 0.75, 50.0, 0.15)\n"
        "assert not K._barrier_h_many.signatures\n"
        "b._hint[:] = (1.0, 2.0, 3.0, 0.5, 1.0)\n"
        "b.warm_up()\n"
        "assert b.warm_start == ((1.0, 2.0, 3.0), 0.5), b.warm_start\n"
        "for k in (K._barrier_kernel, K._barrier_h_many, K._risk_min_batch, K._exact_min):\n"
        "    assert k.signatures, k\n"
        "print('ok')\n")
    from pathlib import Path
    root = Path(__file__).resolve().parents[2]
    r = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr
