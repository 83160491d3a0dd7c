"""The backup row's samples near surfaces (issue 31 item 3): the gradient bound on the stopping
segment itself (SafetyBarrier.segment_gradient_bound, from the splats near it) instead of the
map-wide one (shared.safety.lipschitz, set by the map's worst splat anywhere).

- it bounds the float64 brute-force |grad h_s| at dense points of segments near walls, inside
  floater clouds and beside the room's large splats, and it is well below the map-wide bound;
- certified_samples with it, against the dense reference (h_s of the full brute force every 0.25 mm
  along the segment): the certified lower bound is below every dense value, the sampled minimum
  within the certificate's tolerance of the dense one, and fewer samples than the map-wide bound
  takes (on the code before this change: no segment bound, the same samples as the map-wide);
- a splat's centre on the segment: no local bound (the map-wide one alone).
"""

import math

import numpy as np
import pytest

from benchmarks.barrier_room import room_map, states_near
from shared.safety.backup_segment import certified_samples, segment_lipschitz, target_of
from shared.safety.barrier import BruteForceBarrier, SafetyBarrier
from shared.safety.cbf import BACKUP_DS, BACKUP_MAX_SAMPLES, BACKUP_SKIP, BACKUP_SLACK, BACKUP_TOL
from shared.safety.lipschitz import lipschitz_of

EPS, BETA, R_V, MARGIN = 0.75, 50.0, 0.15, 0.01


@pytest.fixture(scope="module")
def room():
    m = room_map(30_000, seed=3)
    return m, SafetyBarrier(m, EPS, BETA, R_V), BruteForceBarrier(m, EPS, BETA, R_V)


def _segments(m, k: int, seed: int, length: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Segments from points 2-30 cm from a surface splat (some inside floater clouds, some beside
    the large splats) in random directions."""
    rng = np.random.default_rng(seed)
    a = np.vstack([states_near(m, k - k // 3, seed=seed, d_lo=0.02, d_hi=0.3),
                   states_near(m, k // 3, seed=seed + 1, d_lo=0.02, d_hi=0.1, surfaces_only=False)])
    u = rng.normal(size=a.shape)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return [(a[i], a[i] + length * u[i]) for i in range(len(a))]


class _MapWideOnly:
    """The barrier without its segment bound: the samples the map-wide bound alone takes."""

    def __init__(self, barrier: SafetyBarrier) -> None:
        self._b = barrier
        self.index, self.c, self.r_v, self.eps = barrier.index, barrier.c, barrier.r_v, barrier.eps

    def h_many(self, pts: np.ndarray) -> np.ndarray:
        return self._b.h_many(pts)


def test_segment_bound_covers_the_brute_force_gradient(room):
    m, fast, bf = room
    lip = lipschitz_of(fast)
    ratios, tight = [], []
    for a, b in _segments(m, 10, seed=1, length=0.06) + _segments(m, 5, seed=2, length=0.4):
        g = fast.segment_gradient_bound(a, b)
        assert g >= 1.0
        if not math.isfinite(g):
            continue
        worst, h_lo = 0.0, math.inf
        for f in np.linspace(0.0, 1.0, 25):
            v = bf.evaluate(a + f * (b - a))
            worst = max(worst, float(np.linalg.norm(v.grad)))
            h_lo = min(h_lo, v.h)
        assert worst <= g * (1.0 + 1e-12), (a, b, worst, g)
        ratios.append(worst / g)
        tight.append(g / lip(h_lo))
    assert len(ratios) >= 12
    # well below the map-wide bound at the segment's lowest level (the large splats set that one)
    assert float(np.median(tight)) < 0.6, tight


def test_certified_samples_against_the_dense_reference(room):
    m, fast, bf = room
    lip = lipschitz_of(fast)
    n_local = n_wide = 0
    for a, b in _segments(m, 9, seed=4, length=0.06):
        d = float(np.linalg.norm(b - a))
        vhat = (b - a) / d
        h0, h1 = fast.h(a), fast.h(b)
        dense = bf.h_many(a + np.outer(np.linspace(0.0, 1.0, 241) * d, vhat))
        seg = certified_samples(fast, a, vhat, d, h0, h1, MARGIN, lip, BACKUP_TOL, BACKUP_SKIP, BACKUP_DS,
                                BACKUP_MAX_SAMPLES, BACKUP_SLACK)
        wide = certified_samples(_MapWideOnly(fast), a, vhat, d, h0, h1, MARGIN, lip, BACKUP_TOL, BACKUP_SKIP,
                                 BACKUP_DS, BACKUP_MAX_SAMPLES, BACKUP_SLACK)
        assert seg.certified
        if wide.certified:  # (deep inside, the map-wide bound can be infinite: it certifies nothing)
            n_local += seg.n_eval
            n_wide += wide.n_eval
        # the certificate: no dense value below the certified lower bound
        assert float(dense.min()) >= seg.lower_bound - 1e-9, (a, b, dense.min(), seg.lower_bound)
        # and the sampled minimum is no further above the dense one than the target allows
        low = float(seg.hs.min())
        if low < MARGIN + BACKUP_SKIP:
            assert float(dense.min()) >= target_of(low, MARGIN, BACKUP_TOL, BACKUP_SLACK) - 1e-9
        # the samples bracket h_s: lows <= the brute force <= hs (the loose samples' certified error)
        ref = bf.h_many(a + np.outer(seg.fs * d, vhat))
        slack = 1e-12 * np.maximum(np.abs(ref), 1e-3)  # the two sums' rounding
        assert np.all(seg.lows <= ref + slack) and np.all(ref <= seg.hs + slack)
        assert seg.lip <= wide.lip
    assert n_local <= 0.6 * n_wide, (n_local, n_wide)


def test_a_centre_on_the_segment_gives_no_local_bound(room):
    m, fast, _ = room
    mu = m.means[123].astype(np.float64)
    assert fast.segment_gradient_bound(mu - 0.01, mu + 0.01) == math.inf
    lip = lipschitz_of(fast)
    assert segment_lipschitz(fast, mu - 0.01, mu + 0.01, lip)(0.0) == lip(0.0)
    assert fast.segment_gradient_bound(np.array([np.nan, 0.0, 0.0]), mu) == math.inf
