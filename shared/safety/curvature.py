"""The curvature bound of h_s around a stopping segment, kept for the segments of the next ticks.

`CurvatureCapsules.bound(a, b, h_hi)` -> (M, log_far, T), valid for every segment whose two ends lie
within CAPSULE_R of the axis it was computed on (shared.safety.curvature_kernels: h_near'' >= -M, and
>= -M_w from the weighted bound's T, and S_far <= exp(log_far) at every point of the capsule, which is
convex). A robot held at a surface moves its stopping segment by ~v dt a tick (1.5 mm at 0.3 m/s,
200 Hz), so one walk over the splats near the capsule serves the backup row and the shield of several
ticks; a segment outside it gets a new walk on its own axis. The capsule lives in one small array,
`cap`, which the backup row's rounds (shared.safety.segment_kernels) read and write in numba: no return
to Python for it.
"""

from __future__ import annotations

import numpy as np

from shared.safety.curvature_kernels import CAP_HITS, CAP_SIZE, CAP_TAB, CAP_WALKS, N_THR, _capsule_bound
from shared.safety.spatial_index import SpatialIndex


class CurvatureCapsules:
    """The last capsule of one barrier (its index and parameters fixed: a barrier over changed variances
    is a new barrier, with a new capsule)."""

    def __init__(self, index: SpatialIndex, c: float, r_v: float, beta: float) -> None:
        self.index = index
        self.c, self.r_v, self.beta, self.n_splats = float(c), float(r_v), float(beta), int(index.n_splats)
        self.cap = np.zeros(CAP_SIZE)

    @property
    def walks(self) -> int:
        return int(self.cap[CAP_WALKS])

    @property
    def hits(self) -> int:
        return int(self.cap[CAP_HITS])

    def bound(self, a: np.ndarray, b: np.ndarray, h_hi: float) -> tuple[float, float, np.ndarray]:
        """(M, log_far, T) for the segment [a, b] (a, b [3]) whose values reach h_hi at most at its ends,
        T [N_THR] the weighted bound's sums (a copy: the capsule moves on); (inf, 0, -): no bound."""
        big_m, log_far = _capsule_bound(float(a[0]), float(a[1]), float(a[2]), float(b[0]), float(b[1]),
                                        float(b[2]), float(h_hi), self.cap, self.c, self.r_v, self.beta,
                                        self.n_splats, *self.index.grid_args(), self.index.s_geo_rows)
        return float(big_m), float(log_far), self.cap[CAP_TAB:CAP_TAB + N_THR].copy()
