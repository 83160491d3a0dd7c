"""The trajectory cache of the certified fast barrier (shared.safety.barrier.SafetyBarrier, whose
docstring proves it): the candidate splats of one ball around the point where it was built, reused
by the evaluations within delta of that point (shared.safety.barrier_kernels._barrier_kernel).

- `_cache_hit`: whether the cache serves a point at a cut, or must be rebuilt there;
- `_gather`: the barrier's gather at a cut (rho of the splats within the cut's reach, the local
  count); `_gather_build`: the same and, in the same grid walk (`_gather_walk`), the cache's candidates;
- `_gather_list`: the gather over the cache's candidates.

The state vector `cst` [C_SIZE] (its centre q, cut_c, the number of candidates, the local count,
delta, valid, rebuilds, hits) and the candidate buffers are kept per thread by SafetyBarrier.
numba's on-disk cache of barrier_kernels (which inlines these) does not see an edit of this file
alone; shared.osutil.clear_stale_numba_cache, called by every kernel module, drops it after one.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from shared.osutil import clear_stale_numba_cache
from shared.safety.barrier_rows import _rho_row
from shared.safety.cell_kernels import _cell_box

# numba's cache does not see edits of the modules compiled in here
clear_stale_numba_cache(__file__, ("shared.safety.barrier_rows", "shared.safety.cell_kernels",
                                   "shared.safety.risk"))

# the trajectory cache's state vector (SafetyBarrier keeps one per thread)
C_Q0, C_CUT, C_N, C_NBOX, C_DELTA, C_VALID, C_BUILDS, C_HITS, C_LAST, C_SIZE = 0, 3, 4, 5, 6, 7, 8, 9, 10, 13

__all__ = ["C_BUILDS", "C_CUT", "C_DELTA", "C_HITS", "C_LAST", "C_N", "C_NBOX", "C_Q0", "C_SIZE", "C_VALID",
           "_cache_hit", "_gather", "_gather_build", "_gather_list", "_moved_near"]


@numba.njit(cache=True)
def _gather_list(p0: float, p1: float, p2: float, cut: float, c: float, r_v: float, data: np.ndarray,
                 var: np.ndarray, crows: np.ndarray, ckap: np.ndarray, n_c: int,  # [N, 9], [N], [cap] x 2
                 idx: np.ndarray, rho: np.ndarray) -> tuple[int, float]:  # [cap] x 2
    """_gather's evaluation over the trajectory cache's candidates (rows crows[:n_c], kappa_k of
    each in ckap): rho of every candidate within cut + kappa_k of p, in the cache's order."""
    n = 0
    rmin = np.inf
    cap = idx.shape[0]
    for t in range(n_c):
        R = cut + ckap[t]
        if R <= 0.0:
            continue
        j = crows[t]
        e0 = data[j, 0] - p0
        e1 = data[j, 1] - p1
        e2 = data[j, 2] - p2
        if e0 * e0 + e1 * e1 + e2 * e2 < R * R:
            r = _rho_row(p0, p1, p2, data, var, j, c, r_v)
            if n < cap:
                idx[n] = j
                rho[n] = r
            n += 1
            if r < rmin:
                rmin = r
    return n, rmin


@numba.njit(cache=True)
def _moved_near(p0: float, p1: float, p2: float, cst: np.ndarray) -> bool:  # cst [C_SIZE]
    """Whether p is within 2 delta of the last point evaluated (a trajectory, where a rebuilt cache
    pays), and p becomes the last point. Scattered points (a planner's path knots) skip the cache."""
    dl = cst[C_DELTA]
    near: bool = (p0 - cst[C_LAST]) ** 2 + (p1 - cst[C_LAST + 1]) ** 2 + (p2 - cst[C_LAST + 2]) ** 2 <= 4.0 * dl * dl
    cst[C_LAST], cst[C_LAST + 1], cst[C_LAST + 2] = p0, p1, p2
    return near


@numba.njit(cache=True)
def _cache_hit(p0: float, p1: float, p2: float, cut: float, cst: np.ndarray, near: bool) -> int:  # [C_SIZE]
    """0: no cache (delta 0, or p not `near` the last point: _moved_near); 1: the cache serves p at
    this cut; 2: rebuild it around p.

    The cache holds every splat of class k within cut_c + kappa_k + delta of its point q, and n_box
    the splats in the cells within cut_c + delta2 + kappa_k + delta of q (`_gather_build`). For
    |p - q| <= delta and cut <= cut_c every splat within cut + kappa_k of p is held (so the ones not
    evaluated have rho >= cut, as in _gather) and every splat within cut + delta2 + kappa_k of p is
    counted: n_box is a (larger) local count, the tail bound still holds."""
    dl = cst[C_DELTA]
    if not dl > 0.0:
        return 0
    if cst[C_VALID] > 0.0 and cut <= cst[C_CUT]:
        dq = math.sqrt((p0 - cst[C_Q0]) ** 2 + (p1 - cst[C_Q0 + 1]) ** 2 + (p2 - cst[C_Q0 + 2]) ** 2)
        if dq <= dl:
            cst[C_HITS] += 1.0
            return 1
    return 2 if near else 0


@numba.njit(cache=True)
def _gather(p0: float, p1: float, p2: float, cut: float, delta2: float, c: float, r_v: float,
            cls_lo: np.ndarray, cls_cell: np.ndarray, cls_dims: np.ndarray,  # [K, 3], [K], [K, 3]
            cls_off: np.ndarray, cls_smax: np.ndarray,  # [K], [K]
            cell_start: np.ndarray, data: np.ndarray, var: np.ndarray,  # CSR, [N, 9], [N]
            idx: np.ndarray, rho: np.ndarray) -> tuple[int, int, float]:  # [cap] x 2
    """rho of every splat of class k within cut + kappa_k of p, stored (up to len(idx)) whatever
    its value. Returns (n evaluated, n in the cells within cut + delta2 + kappa_k, the min rho):
    every splat not evaluated has rho >= cut, and every splat not counted has rho >= cut + delta2."""
    n, n_box, rmin, _ = _gather_walk(p0, p1, p2, cut, 0.0, delta2, c, r_v, cls_lo, cls_cell, cls_dims, cls_off,
                                     cls_smax, cell_start, data, var, idx, rho, idx, rho, False)
    return n, n_box, rmin


@numba.njit(cache=True)
def _gather_build(p0: float, p1: float, p2: float, cut: float, grow: float, delta2: float, c: float, r_v: float,
                  cls_lo: np.ndarray, cls_cell: np.ndarray, cls_dims: np.ndarray, cls_off: np.ndarray,
                  cls_smax: np.ndarray, cell_start: np.ndarray, data: np.ndarray, var: np.ndarray,
                  idx: np.ndarray, rho: np.ndarray, crows: np.ndarray,  # [cap] x 3
                  ckap: np.ndarray) -> tuple[int, int, float, int]:  # [cap]
    """_gather at this cut and, in the same walk, the cache's candidates at cut + grow: the rows
    within cut + grow + kappa_k of p (and their kappa_k) into crows, ckap. The count is taken over
    the cells within cut + grow + delta2 + kappa_k (a larger local count, valid for this cut too).
    Returns (n evaluated, n_box, min rho, n candidates)."""
    return _gather_walk(p0, p1, p2, cut, grow, delta2, c, r_v, cls_lo, cls_cell, cls_dims, cls_off, cls_smax,
                        cell_start, data, var, idx, rho, crows, ckap, True)


@numba.njit(cache=True, inline="always")
def _gather_walk(p0: float, p1: float, p2: float, cut: float, grow: float, delta2: float, c: float, r_v: float,
                 cls_lo: np.ndarray, cls_cell: np.ndarray, cls_dims: np.ndarray,  # [K, 3], [K], [K, 3]
                 cls_off: np.ndarray, cls_smax: np.ndarray,  # [K], [K]
                 cell_start: np.ndarray, data: np.ndarray, var: np.ndarray,  # CSR, [N, 9], [N]
                 idx: np.ndarray, rho: np.ndarray, crows: np.ndarray,  # [cap] x 3
                 ckap: np.ndarray, build: bool) -> tuple[int, int, float, int]:  # [cap]
    """The walk of _gather (build=False: the count box at cut + delta2 + kappa_k) and of
    _gather_build (build=True: the candidates at Ro = cut + grow + kappa_k, the count box at
    Ro + delta2, grow >= 0), each radius in its own float order. Inlined into both with `build` a
    constant, so that its branches fold away (a flag read at run time cost ~5 % of an evaluation)."""
    n = 0
    n_c = 0
    n_box = 0
    rmin = np.inf
    cap = idx.shape[0]
    cap_c = min(crows.shape[0], ckap.shape[0]) if build else 0
    for k in range(cls_lo.shape[0]):
        kap = c * cls_smax[k] + r_v
        R = cut + kap
        R2 = R * R if R > 0.0 else -1.0
        if build:
            Ro = cut + grow + kap
            Rc = Ro + delta2
        else:
            Ro = R
            Rc = cut + delta2 + kap
        Ro2 = Ro * Ro
        if Rc <= 0.0:
            continue
        h = cls_cell[k]
        lo0, lo1, lo2 = cls_lo[k, 0], cls_lo[k, 1], cls_lo[k, 2]
        d0, d1, d2 = cls_dims[k, 0], cls_dims[k, 1], cls_dims[k, 2]
        # the count box (radius Rc) and, inside it, the gather box (radius Ro)
        cx0, cx1, cy0, cy1, cz0, cz1 = _cell_box(p0, p0, p1, p1, p2, p2, Rc, lo0, lo1, lo2, h, d0, d1, d2)
        if cx1 < cx0 or cy1 < cy0 or cz1 < cz0:
            continue
        if Ro > 0.0:
            ix0, ix1, iy0, iy1, iz0, iz1 = _cell_box(p0, p0, p1, p1, p2, p2, Ro, lo0, lo1, lo2, h, d0, d1, d2)
        else:
            ix0, ix1, iy0, iy1, iz0, iz1 = 1, 0, 1, 0, 1, 0
        off = cls_off[k]
        for ix in range(cx0, cx1 + 1):
            in_x = ix0 <= ix <= ix1
            # the x distance from p to this column of cells
            dx = max(0.0, max(lo0 + ix * h - p0, p0 - (lo0 + (ix + 1) * h)))
            for iy in range(cy0, cy1 + 1):
                base = off + (ix * d1 + iy) * d2
                n_box += cell_start[base + cz1 + 1] - cell_start[base + cz0]
                if not (in_x and iy0 <= iy <= iy1 and iz0 <= iz1):
                    continue
                # only the cells of this column that the ball reaches
                dy = max(0.0, max(lo1 + iy * h - p1, p1 - (lo1 + (iy + 1) * h)))
                rz2 = Ro2 - dx * dx - dy * dy
                if rz2 <= 0.0:
                    continue
                rz = math.sqrt(rz2)
                jz0 = max(iz0, int(math.floor((p2 - rz - lo2) / h)))
                jz1 = min(iz1, int(math.floor((p2 + rz - lo2) / h)))
                if jz1 < jz0:
                    continue
                for j in range(cell_start[base + jz0], cell_start[base + jz1 + 1]):
                    e0 = data[j, 0] - p0
                    e1 = data[j, 1] - p1
                    e2 = data[j, 2] - p2
                    d2_ = e0 * e0 + e1 * e1 + e2 * e2
                    if build and d2_ < Ro2:
                        if n_c < cap_c:
                            crows[n_c] = j
                            ckap[n_c] = kap
                        n_c += 1
                    if d2_ < R2:  # (then d2_ < Ro2 too: grow >= 0)
                        r = _rho_row(p0, p1, p2, data, var, j, c, r_v)
                        if n < cap:
                            idx[n] = j
                            rho[n] = r
                        n += 1
                        if r < rmin:
                            rmin = r
    return n, n_box, rmin, n_c
