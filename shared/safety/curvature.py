"""The curvature bound of h_s around a stopping segment, kept for the segments of the next ticks.

`CurvatureCapsules.bound(a, b, h_hi)` -> (M, log_far) valid for every segment whose two ends lie within
CAPSULE_R of the axis it was computed on (shared.safety.curvature_kernels: h_near'' >= -M, S_far <=
exp(log_far) at every point of the capsule, which is convex). A robot held at a surface moves its stopping
segment by ~v dt a tick (1.5 mm at 0.3 m/s, 200 Hz), so one walk over the splats near the capsule serves
the backup row and the shield of several ticks; a segment outside the capsule gets a new one on its own
axis. The walk's reach is chosen so that the far splats' share of the bound stays below CURVATURE_EPS for
values of h_s up to the query's ends + H_PAD (higher ones get a larger share, still certified: the
intervals take it from their own values).
"""

from __future__ import annotations

import math

import numpy as np

from shared.safety.curvature_kernels import _segment_curvature
from shared.safety.spatial_index import SpatialIndex

CAPSULE_R = 0.01  # [m] the segments served by one walk: both ends within this of its axis
CURVATURE_EPS = 1e-4  # [m] the far splats' share of the bound aimed at (BACKUP_TOL is 2 mm)
H_PAD = 0.05  # [m] above the query's ends: the values of h_s the reach is chosen for
REACH_MAX = 1.5  # [m] a longer reach (a very sparse or very high query) is not walked: no bound


def _to_axis(q: tuple[float, ...], a: tuple[float, ...], b: tuple[float, ...]) -> float:
    """The distance from q to the segment [a, b] (3 floats each)."""
    abx, aby, abz = b[0] - a[0], b[1] - a[1], b[2] - a[2]
    qx, qy, qz = q[0] - a[0], q[1] - a[1], q[2] - a[2]
    den = abx * abx + aby * aby + abz * abz
    t = 0.0 if den <= 0.0 else min(max((qx * abx + qy * aby + qz * abz) / den, 0.0), 1.0)
    return math.sqrt((qx - t * abx) ** 2 + (qy - t * aby) ** 2 + (qz - t * abz) ** 2)


class CurvatureCapsules:
    """The last capsule's bound of one barrier (its index and parameters fixed: SafetyBarrier builds
    a new barrier, and with it a new cache, when the map's variances change)."""

    def __init__(self, index: SpatialIndex, c: float, r_v: float, beta: float) -> None:
        self.index = index
        self.c, self.r_v, self.beta, self.n_splats = float(c), float(r_v), float(beta), int(index.n_splats)
        self._last: tuple[tuple[float, ...], tuple[float, ...], float, float, float] | None = None  # a, b, hi, M, log
        self.walks = 0
        self.hits = 0

    def reach_for(self, h: float) -> float:
        """The walk's reach: the far splats (rho >= reach - r_v) weigh <= CURVATURE_EPS beta of the sum
        wherever h_s <= h: N exp(-beta (reach - r_v - h)) <= CURVATURE_EPS beta."""
        return (self.r_v + max(h, 0.0)
                + (math.log(max(self.n_splats, 1)) - math.log(CURVATURE_EPS * self.beta)) / self.beta)

    def bound(self, a: np.ndarray, b: np.ndarray, h_hi: float) -> tuple[float, float]:
        """(M, log_far) for the segment [a, b] (a, b [3]) whose values reach h_hi at most at its ends;
        (inf, 0): no bound."""
        qa, qb = tuple(float(x) for x in a), tuple(float(x) for x in b)
        if not all(math.isfinite(x) for x in qa + qb) or not math.isfinite(h_hi):
            return math.inf, 0.0
        last = self._last
        if (last is not None and h_hi <= last[2] and _to_axis(qa, last[0], last[1]) <= CAPSULE_R
                and _to_axis(qb, last[0], last[1]) <= CAPSULE_R):
            self.hits += 1
            return last[3], last[4]
        reach = self.reach_for(h_hi + H_PAD)  # the capsule serves later queries up to H_PAD higher
        if reach > REACH_MAX:
            return math.inf, 0.0
        big_m, log_far, _ = _segment_curvature(qa[0], qa[1], qa[2], qb[0], qb[1], qb[2], CAPSULE_R, reach, self.c,
                                               self.r_v, self.beta, self.n_splats, *self.index.grid_args(),
                                               self.index.s_geo_rows)
        self.walks += 1
        self._last = (qa, qb, h_hi + H_PAD, float(big_m), float(log_far))
        return float(big_m), float(log_far)
