"""SafetyBarrier along a segment: the backup row's and the shield's certified samples, and the segment's bounds.

`SegmentQueries` is mixed into shared.safety.barrier.SafetyBarrier and reads its state (the index, the
samples' warm start and scratch, the curvature capsule). Its numba kernels are in
shared.safety.segment_kernels (the rounds of certified samples) and shared.safety.curvature_kernels
(the segment's gradient and curvature bounds); shared.safety.backup_segment and .backup_shield call them.

- `segment_rounds`: backup_segment.certified_samples' whole loop in one numba call, from known end values.
- `segment_low`: backup_shield.backup_value's samples in one call: the segment's ends, the early test, then
  the same rounds (the shield checks the tick it commands: before, ~0.15 ms of Python around its two kernel
  calls on the slowest steps near surfaces, issue 31).
- `segment_curvature`, `segment_gradient_bound`: the bounds the rounds use, for the Python loop and the tests.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from shared.safety.curvature import CurvatureCapsules
from shared.safety.curvature_kernels import _segment_slope, capsule_gradient
from shared.safety.segment_kernels import (
    CERTIFIED,
    EARLY,
    FAILED,
    GROW,
    NEED_LEVEL,
    S_G,
    S_G_SEG,
    S_K,
    S_LB,
    S_LEVEL,
    S_LEVEL_IDX,
    S_LOW,
    S_N_EVAL,
    ST_SIZE,
    _segment_low,
    _segment_rounds,
)
from shared.safety.spatial_index import SpatialIndex

SEGMENT_REACH = 0.3  # [m] segment_gradient_bound visits the splats within this (+ c s_max,k) of the segment

GridArgs = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]
Bounds = tuple[float, float, float, float, float]  # margin, tol, skip, slack, ds
Limits = tuple[int, int, int]  # max samples, max rounds, split max
Levels = tuple[float, float, int]  # the level grid: top, step, top index (shared.safety.level_table.LEVEL_GRID)


class SegmentQueries:
    """The segment methods of SafetyBarrier (module docstring); the attributes below are the barrier's."""

    index: SpatialIndex
    tol: float
    c: float
    n_splats: int
    _args: GridArgs  # SpatialIndex.grid_args()
    _sample_hint: np.ndarray  # [5]
    _sample_scratch: Any  # barrier._Scratch
    _curvature: CurvatureCapsules

    if TYPE_CHECKING:
        def sample_tolerance(self, tol: float, h_floor: float) -> tuple[float, float, float]: ...

        def _h_many_args(self, tol: float | None = None, h_floor: float = ...,
                         scratch: Any = None) -> tuple[Any, ...]: ...

    def segment_rounds(self, p: np.ndarray, vhat: np.ndarray, d: float, h0: float, h1: float,  # p, vhat [3]
                       bounds: Bounds, limits: Limits, levels: Levels, lip: Callable[[float], float],
                       lip_tab: np.ndarray,  # [L]
                       sample: tuple[float, float, float] | None = None,  # sample_tolerance's (tol, floor, scale)
                       ) -> tuple[np.ndarray, np.ndarray, int, bool, float, float, float, np.ndarray]:
        """shared.safety.backup_segment.certified_samples' loop in one numba call (its h samples as
        sample_h_many gives them: the same warm starts; the bounds on the certified lower values
        h_E - err_scale max(|h_E|, floor); G the smaller of lip and segment_gradient_bound on
        [p, p + d vhat]; where a round would split, the curvature bound too: segment_curvature);
        -> (fs, hs (the values h_E), n_eval, certified, lower bound (nan when not certified), g, the
        segment's own bound (inf: none), lip_tab: the level table, grown when a level fell below it).
        sample=None: the barrier's own tolerance."""
        code, st, fs, hs, lip_tab = self._rounds(None, p, vhat, d, h0, h1, bounds, limits, levels, lip, lip_tab,
                                                 sample)
        certified = code == CERTIFIED
        return (fs, hs, int(st[S_N_EVAL]), certified, float(st[S_LB]) if certified else math.nan, float(st[S_G]),
                float(st[S_G_SEG]), lip_tab)

    def segment_low(self, p: np.ndarray, vhat: np.ndarray, d: float, g_skip: float,  # p, vhat [3]
                    bounds: Bounds, limits: Limits, levels: Levels, lip: Callable[[float], float],
                    lip_tab: np.ndarray, sample: tuple[float, float, float],
                    ) -> tuple[bool, float, np.ndarray, np.ndarray, float, np.ndarray]:
        """backup_shield.backup_value's samples in one numba call (segment_kernels._segment_low): h_E at the
        segment's ends as sample_h_many([p, p + d vhat]) gives them, the early test (lo_0 + lo_1 - g_skip d) / 2
        >= margin + skip on their lower values, else segment_rounds from those ends; -> (certified, or passed the
        early test; the least certified lower value of the samples; fs, hs; the segment's own bound; lip_tab).
        The same bits as those calls one after the other (tests/safety/test_backup_value_fused.py)."""
        code, st, fs, hs, lip_tab = self._rounds(g_skip, p, vhat, d, math.nan, math.nan, bounds, limits, levels,
                                                 lip, lip_tab, sample)
        return code in (CERTIFIED, EARLY), float(st[S_LOW]), fs, hs, float(st[S_G_SEG]), lip_tab

    def _rounds(self, g_skip: float | None, p: np.ndarray, vhat: np.ndarray, d: float, h0: float, h1: float,
                bounds: Bounds, limits: Limits, levels: Levels, lip: Callable[[float], float], lip_tab: np.ndarray,
                sample: tuple[float, float, float] | None,
                ) -> tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """_segment_rounds (g_skip None: from the end values h0, h1) or _segment_low, resumed until it ends, doing
        what it hands back for (a level of lip the table lacks, larger scratch buffers); -> (its code, its state
        st, fs and hs [k], lip_tab)."""
        margin, tol, skip, slack, ds = bounds
        max_samples, max_rounds, split_max = limits
        top, step, top_index = levels
        # h_floor 0: the barrier's own floor (sample_tolerance never goes below it)
        s_tol, s_floor, err_scale = self.sample_tolerance(self.tol, 0.0) if sample is None else sample
        size = max(int(math.ceil(d / ds)), 2) + 2 + max_samples
        fs, hs, pend_f, pend_h = np.empty(size), np.empty(size), np.empty(size), np.empty(size)
        pend_pts, st = np.empty((size, 3)), np.zeros(ST_SIZE)
        sc = self._sample_scratch
        segment = (float(p[0]), float(p[1]), float(p[2]), float(vhat[0]), float(vhat[1]), float(vhat[2]), d)
        while True:
            rest = (margin, tol, skip, slack, ds, err_scale, max_samples, max_rounds, split_max, SEGMENT_REACH,
                    self.index.s_geo_rows, lip_tab, top, step, top_index, fs, hs, pend_f, pend_h, pend_pts, st,
                    self._sample_hint, self._curvature.cap, self._h_many_args(s_tol, s_floor, sc))
            if g_skip is None:
                code = _segment_rounds(*(*segment, h0, h1, *rest))
            else:
                code = _segment_low(*(g_skip, *segment, *rest))
            if code == NEED_LEVEL:
                t = int(st[S_LEVEL_IDX])
                if t >= len(lip_tab):
                    lip_tab = np.concatenate([lip_tab, np.full(t + 1 - len(lip_tab) + len(lip_tab), np.nan)])
                g = lip(float(st[S_LEVEL]))
                lip_tab[t] = g if g == g else math.inf  # NaN (no bound) breaks the loop as inf does
                continue
            if code == GROW:
                sc.grow(int(-sc.res[15]), self.n_splats)
                continue
            if code == FAILED:  # pragma: no cover
                raise RuntimeError("SafetyBarrier: the cutoff bound did not converge")
            k = int(st[S_K])
            return code, st, fs[:k].copy(), hs[:k].copy(), lip_tab

    def segment_curvature(self, a: np.ndarray, b: np.ndarray, h_hi: float) -> tuple[float, float, np.ndarray]:
        """(M, log_far, T): h_s >= min(lo_a, lo_b) - M_w w^2 / 8 - eps on an interval of [a, b] (a, b [3]),
        M_w <= M from T and eps from log_far (shared.safety.curvature_kernels.curvature_lower); h_hi: the
        larger value at its ends. From the last capsule when [a, b] lies in it (shared.safety.curvature);
        (inf, 0, -): no bound."""
        return self._curvature.bound(np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64), float(h_hi))

    def segment_gradient_bound(self, a: np.ndarray, b: np.ndarray) -> float:
        """G >= |grad h_s| at every point of the segment [a, b] (a, b [3]), from the splats near it.

        grad h_s is a convex combination of the grad rho_i, and |grad rho_i|^2 = 1 + t_i^2 with
        t_i <= c (sqrt A_i - sqrt B_i) / m_i (shared.safety.lipschitz: Bhatia-Davis, maximised over
        u^T Sigma u + sigma^2 in [B_i, A_i]) <= c sqrt A_i / D_i, m_i = |mu_i - q| >= D_i the distance
        from mu_i to the segment. The splats within SEGMENT_REACH + c s_max,k of it (class k) are
        visited; any other has t_i <= c s_max,k / (SEGMENT_REACH + c s_max,k) < 1. So G = sqrt(1 +
        max_i t_i^2), at every level of h (the map-wide lipschitz_of(level) bounds every point where
        h >= level: the far splats set it, a large flat splat anywhere in the map; near the segment
        they are few). The kept curvature capsule's bound serves a segment inside it (its walk bounds
        the same t_i over the whole capsule: shared.safety.curvature), as in the rounds. inf when a
        splat's centre lies on the segment."""
        a = np.asarray(a, dtype=np.float64)
        b = np.asarray(b, dtype=np.float64)
        if not (np.isfinite(a).all() and np.isfinite(b).all() and a.shape == b.shape == (3,)):
            return math.inf
        a0, a1, a2, b0, b1, b2 = float(a[0]), float(a[1]), float(a[2]), float(b[0]), float(b[1]), float(b[2])
        g = float(capsule_gradient(a0, a1, a2, b0, b1, b2, self._curvature.cap))
        if g < math.inf:
            return g
        t = _segment_slope(a0, a1, a2, b0, b1, b2, SEGMENT_REACH, self.c, *self._args, self.index.s_geo_rows)
        return math.sqrt(1.0 + t * t) if math.isfinite(t) else math.inf
