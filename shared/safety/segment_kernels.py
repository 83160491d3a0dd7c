"""The backup row's certified samples (shared.safety.backup_segment.certified_samples) in one numba call.

`_segment_rounds` runs the whole loop of certified_samples: the first samples ds apart, then the
rounds (target, the gradient bound at its level, the intervals' lower bounds, the split; from the first
round that would split, the curvature capsule's bound too: `cap`, read and written here through
shared.safety.curvature_kernels._capsule_bound, whose gradient bound also serves as the segment's own
inside it), with the
samples evaluated by shared.safety.barrier_kernels._barrier_h_many in the order the Python loop
evaluates them (the same warm starts: the same h, bitwise). Before, each round was ~10 numpy calls
on arrays of 5-40 samples and one h_many call, ~0.1 ms of Python a round near surfaces.

It stops and hands back to Python (which resumes it with the state it left in `fs`, `hs`, `pend`
and `st`) where Python is needed:
- NEED_LEVEL: the map-wide gradient bound at a level not yet in `lip_tab` (the caller fills
  lip_tab[st[S_LEVEL_IDX]] with lip(st[S_LEVEL]) and resumes);
- GROW: the barrier's scratch buffers are too small for a sample (res[15] = -need: the caller grows
  them and resumes with the pending samples from st[S_PEND_DONE] on, as SafetyBarrier.h_many does).
It ends with CERTIFIED (st[S_LB] = the least interval bound, >= the target), or with OUT_OF_BUDGET
(the budget, the rounds or an infinite bound: the caller takes the fallback bound), as the loop does.

The samples are to the looser tolerance of SafetyBarrier.sample_h_many (`hm` carries its tol and floor,
and the samples' own warm start `hint` and scratch), and every bound is on the certified lower values
h - err_scale max(|h|, floor) (`_lower`), the target on the computed ones: backup_segment's docstring.

The level grid is shared.safety.lipschitz.lipschitz_of's: levels rounded down to `step`, at most
`top`; lip_tab[j] holds G at the level top_index - j (in steps), NaN until computed.
"""

from __future__ import annotations

import math
from typing import Any

import numba
import numpy as np

from shared.osutil import clear_stale_numba_cache
from shared.safety.barrier_kernels import _barrier_h_many
from shared.safety.curvature_kernels import (
    CAP_TAB,
    N_THR,
    _capsule_bound,
    _curvature_lower,
    _curvature_pieces,
    _segment_slope,
    capsule_gradient,
)

# numba's cache does not see edits of the modules compiled in here
clear_stale_numba_cache(__file__, ("shared.safety.barrier_kernels", "shared.safety.barrier_cache",
                                   "shared.safety.barrier_rows", "shared.safety.cell_kernels", "shared.safety.risk",
                                   "shared.safety.curvature_kernels"))

CERTIFIED, OUT_OF_BUDGET, NEED_LEVEL, GROW, FAILED, EARLY = 1, 2, 3, 4, 5, 6
# st[...]: the state kept between calls (S_ENDS on: _segment_low's)
(S_K, S_N_EVAL, S_ROUNDS, S_N_PEND, S_PEND_DONE, S_G, S_LB, S_LEVEL, S_LEVEL_IDX, S_STARTED, S_G_SEG,
 S_M, S_LOG_FAR, S_ENDS, S_H0, S_H1, S_LOW, S_TAB) = range(18)
ST_SIZE = S_TAB + N_THR  # st[S_TAB:]: the capsule's T_k, copied with S_M (curvature_kernels._weighted_m)


@numba.njit(cache=True)
def _merge(fs: np.ndarray, hs: np.ndarray, k: int, pf: np.ndarray, ph: np.ndarray, n: int) -> int:  # -> the new K
    """Merge the sorted pending samples (pf, ph)[:n] into (fs, hs)[:k] in place, as a stable sort of
    the concatenation (old first on a tie)."""
    i, j, w = k - 1, n - 1, k + n - 1
    while j >= 0:
        if i >= 0 and fs[i] > pf[j]:
            fs[w], hs[w] = fs[i], hs[i]
            i -= 1
        else:
            fs[w], hs[w] = pf[j], ph[j]
            j -= 1
        w -= 1
    return k + n


@numba.njit(cache=True, inline="always")
def _lower(h: float, err_scale: float, h_floor: float) -> float:
    """The certified lower value of a sample h_E (backup_segment.sample_errors, the same float operations)."""
    return h - err_scale * max(abs(h), h_floor)


@numba.njit(cache=True)
def _lower_values(hs: np.ndarray, scale: float, floor: float) -> np.ndarray:  # [K] -> [K]
    """backup_segment's hs - sample_errors(hs, scale, floor) in one call (the same float operations: the same bits)."""
    out = np.empty(len(hs))
    for i in range(len(hs)):
        out[i] = _lower(hs[i], scale, floor)
    return out


@numba.njit(cache=True)
def _minima(hs: np.ndarray, band: float, max_rows: int) -> np.ndarray:  # [K] -> the minima, lowest first
    """backup_segment.local_minima's loop: the samples' local minima within band of the lowest."""
    k = len(hs)
    if k == 0:
        return np.empty(0, np.int64)
    level = hs.min() + band
    idx = np.empty(k, np.int64)
    n = 0
    for i in range(k):
        h = hs[i]
        if (i == 0 or h <= hs[i - 1]) and (i == k - 1 or h < hs[i + 1]) and h <= level:  # a plateau: its last
            idx[n] = i
            n += 1
    idx = idx[:n]
    order = np.argsort(hs[idx], kind="mergesort")  # stable, as np.argsort(kind="stable")
    return idx[order][:max(max_rows, 0)]


@numba.njit(cache=True, inline="always")
def _interval_pieces(lo_a: float, lo_b: float, h_a: float, h_b: float, df: float, d: float, g: float,
                     g_seg: float, big_m: float, log_far: float, beta: float, target: float, tol: float,
                     split_max: int, tab: np.ndarray) -> tuple[int, float]:
    """One interval of a round, f in [f_a, f_a + df]: (1 when it reaches the target, else the pieces to
    split it into: the fewer that the two bounds ask for, in [2, split_max]; its certified lower bound,
    the larger of the gradient bound's (lo_a + lo_b - g w) / 2 and, once asked for (big_m not NaN), the
    curvature bound's, curvature_kernels._curvature_lower). The gradient bound's float operations are
    backup_segment's (lower_bounds, the split): the same bits."""
    w = df * d
    lb = 0.5 * (lo_a + lo_b - g * df * d)
    if lb < target and big_m == big_m:
        lb = max(lb, _curvature_lower(lo_a, lo_b, h_a, h_b, w, big_m, log_far, g_seg, beta, tab))
    if not lb < target:
        return 1, lb
    n = float(math.ceil(g * w / (2.0 * max(min(lo_a, lo_b) - target, tol))))
    if big_m == big_m:
        n = min(n, _curvature_pieces(lo_a, lo_b, h_a, h_b, w, big_m, log_far, g_seg, beta, target, tab))
    return int(min(max(n, 2.0), split_max)), lb


@numba.njit(cache=True)
def _segment_rounds(p0: float, p1: float, p2: float, v0: float, v1: float, v2: float, d: float,
                    h0: float, h1: float, margin: float, tol: float, skip: float, slack: float, ds: float,
                    err_scale: float, max_samples: int, max_rounds: int, split_max: int, reach: float,
                    s_geo: np.ndarray,  # [N]
                    lip_tab: np.ndarray, top: float, step: float, top_index: int,  # [L]
                    fs: np.ndarray, hs: np.ndarray, pend_f: np.ndarray, pend_h: np.ndarray,  # [B] each
                    pend_pts: np.ndarray, st: np.ndarray, hint: np.ndarray,  # [B, 3], [ST_SIZE], [5]
                    cap: np.ndarray,  # [CAP_SIZE] the curvature capsule (shared.safety.curvature), read and written
                    hm: tuple[Any, ...]) -> int:  # _barrier_h_many's arguments after `hint`
    """See the module docstring; `hm` is passed on to _barrier_h_many as it is (SafetyBarrier._h_many_args:
    hint_range, the cold cut, the samples' tolerance and floor (hm[7], hm[8]), c (hm[5]), the grid
    arguments (hm[11:19]), the scratch). The bounds use the certified lower values
    hs - err_scale max(|hs|, floor) (_lower); the target, the computed values hs."""
    res = hm[25]  # the scratch's result vector: res[15] < 0 asks for larger buffers
    h_floor = hm[8]
    if st[S_STARTED] == 0.0:  # the first samples: linspace(0, 1, k + 1), the ends known
        # the segment's own gradient bound (SafetyBarrier.segment_gradient_bound; inf: none, a centre on it)
        # (the kept curvature capsule's when the segment lies in it: SafetyBarrier.segment_gradient_bound's rule)
        g_cap = capsule_gradient(p0, p1, p2, p0 + d * v0, p1 + d * v1, p2 + d * v2, cap)
        if g_cap < math.inf:
            st[S_G_SEG] = g_cap
        else:
            cls_lo, cls_cell, cls_dims, cls_off, cls_smax, cell_start, data, var = hm[11:19]
            t = _segment_slope(p0, p1, p2, p0 + d * v0, p1 + d * v1, p2 + d * v2, reach, hm[5], cls_lo, cls_cell,
                               cls_dims, cls_off, cls_smax, cell_start, data, var, s_geo)
            st[S_G_SEG] = math.sqrt(1.0 + t * t) if math.isfinite(t) else math.inf
        k = max(int(math.ceil(d / ds)), 2)
        inv = 1.0 / k
        fs[0], hs[0], fs[1], hs[1] = 0.0, h0, 1.0, h1
        for i in range(1, k):
            f = i * inv
            pend_f[i - 1] = f
            pend_pts[i - 1, 0] = p0 + (f * d) * v0
            pend_pts[i - 1, 1] = p1 + (f * d) * v1
            pend_pts[i - 1, 2] = p2 + (f * d) * v2
        st[S_K], st[S_N_EVAL], st[S_ROUNDS], st[S_N_PEND], st[S_PEND_DONE] = 2.0, k - 1, 0.0, k - 1, 0.0
        st[S_G], st[S_STARTED], st[S_M], st[S_LOG_FAR] = math.nan, 1.0, math.nan, math.nan
    g_seg = st[S_G_SEG]
    beta = hm[4]
    while True:
        n_pend, done = int(st[S_N_PEND]), int(st[S_PEND_DONE])
        if n_pend > 0:
            while done < n_pend:
                got = _barrier_h_many(pend_pts[done:n_pend], pend_h[done:n_pend], hint, *hm)
                done += got
                if done < n_pend:
                    st[S_PEND_DONE] = done
                    return GROW if res[15] < 0.0 else FAILED
            st[S_K] = _merge(fs, hs, int(st[S_K]), pend_f, pend_h, n_pend)
            st[S_N_PEND], st[S_PEND_DONE] = 0.0, 0.0
        kk = int(st[S_K])
        if st[S_ROUNDS] >= max_rounds:
            return OUT_OF_BUDGET
        h_min = hs[0]
        for i in range(1, kk):
            h_min = min(h_min, hs[i])
        target = min(h_min - tol - slack * max(h_min - margin, 0.0), margin + skip)
        if not math.isfinite(target):
            g = g_seg  # lip(target) = inf there; the tightened bound is g_seg
        else:
            j = int(math.floor(min(target, top) / step + 1e-9))
            t = top_index - j
            g = lip_tab[t] if t < lip_tab.shape[0] else math.nan
            if g != g:  # not in the table yet (or beyond it): Python computes it
                st[S_LEVEL], st[S_LEVEL_IDX] = target, t
                return NEED_LEVEL
            g = min(g, g_seg)
        st[S_G] = g
        if not math.isfinite(g):
            return OUT_OF_BUDGET
        st[S_ROUNDS] += 1.0
        big_m, log_far = st[S_M], st[S_LOG_FAR]  # NaN: not asked for yet (the bound is then the gradient's alone)
        tab = st[S_TAB:S_TAB + N_THR]
        lb_min = math.inf
        need = 0
        lo_next = _lower(hs[0], err_scale, h_floor)
        for i in range(kk - 1):
            lo_i, lo_next = lo_next, _lower(hs[i + 1], err_scale, h_floor)
            n, lb = _interval_pieces(lo_i, lo_next, hs[i], hs[i + 1], fs[i + 1] - fs[i], d, g, g_seg, big_m,
                                     log_far, beta, target, tol, split_max, tab)
            need += n - 1
            lb_min = min(lb_min, lb)
        if need == 0:
            st[S_LB] = lb_min
            return CERTIFIED
        if big_m != big_m:  # a split: the curvature bound first (the capsule's, or a walk), and this round again
            cls_lo, cls_cell, cls_dims, cls_off, cls_smax, cell_start, data, var = hm[11:19]
            st[S_M], st[S_LOG_FAR] = _capsule_bound(p0, p1, p2, p0 + d * v0, p1 + d * v1, p2 + d * v2, max(h0, h1), cap,
                                                    hm[5], hm[6], beta, hm[9], cls_lo, cls_cell, cls_dims, cls_off,
                                                    cls_smax, cell_start, data, var, s_geo)
            st[S_TAB:S_TAB + N_THR] = cap[CAP_TAB:CAP_TAB + N_THR]
            st[S_ROUNDS] -= 1.0
            continue
        if int(st[S_N_EVAL]) + need > max_samples:
            return OUT_OF_BUDGET
        w = 0
        lo_next = _lower(hs[0], err_scale, h_floor)
        for i in range(kk - 1):
            lo_i, lo_next = lo_next, _lower(hs[i + 1], err_scale, h_floor)
            df = fs[i + 1] - fs[i]
            n, _ = _interval_pieces(lo_i, lo_next, hs[i], hs[i + 1], df, d, g, g_seg, big_m, log_far, beta, target,
                                    tol, split_max, tab)
            for q in range(1, n):
                f = fs[i] + df * q / n
                pend_f[w] = f
                pend_pts[w, 0] = p0 + (f * d) * v0
                pend_pts[w, 1] = p1 + (f * d) * v1
                pend_pts[w, 2] = p2 + (f * d) * v2
                w += 1
        st[S_N_EVAL] += need
        st[S_N_PEND], st[S_PEND_DONE] = w, 0.0


@numba.njit(cache=True)
def _segment_low(g_skip: float, p0: float, p1: float, p2: float, v0: float, v1: float, v2: float, d: float,
                 margin: float, tol: float, skip: float, slack: float, ds: float, err_scale: float, max_samples: int,
                 max_rounds: int, split_max: int, reach: float, s_geo: np.ndarray, lip_tab: np.ndarray, top: float,
                 step: float, top_index: int, fs: np.ndarray, hs: np.ndarray, pend_f: np.ndarray, pend_h: np.ndarray,
                 pend_pts: np.ndarray, st: np.ndarray, hint: np.ndarray, cap: np.ndarray, hm: tuple[Any, ...]) -> int:
    """shared.safety.backup_shield.backup_value's samples in one call (resumed as _segment_rounds is): h_E at
    the segment's two ends (as sample_h_many([p, p + d vhat]) gives them: the same warm start, then the same
    points), the early test (lo_0 + lo_1 - g_skip d) / 2 >= margin + skip on their lower values (EARLY), else
    _segment_rounds from those ends. st[S_LOW]: the least lower value of the samples (Python's min(lo_0, lo_1)
    when EARLY, which needs both finite; after the rounds NaN when any is, as numpy's min). Its float operations
    are backup_value's: the same bits."""
    res = hm[25]
    h_floor = hm[8]
    if st[S_ENDS] == 0.0:
        pend_pts[0, 0], pend_pts[0, 1], pend_pts[0, 2] = p0, p1, p2
        pend_pts[1, 0], pend_pts[1, 1], pend_pts[1, 2] = p0 + v0 * d, p1 + v1 * d, p2 + v2 * d
        done = int(st[S_PEND_DONE])
        done += _barrier_h_many(pend_pts[done:2], pend_h[done:2], hint, *hm)
        if done < 2:
            st[S_PEND_DONE] = done
            return GROW if res[15] < 0.0 else FAILED
        st[S_H0], st[S_H1], st[S_PEND_DONE], st[S_ENDS] = pend_h[0], pend_h[1], 0.0, 1.0
        lo0, lo1 = _lower(pend_h[0], err_scale, h_floor), _lower(pend_h[1], err_scale, h_floor)
        if (lo0 + lo1 - g_skip * d) / 2.0 >= margin + skip:
            st[S_LOW] = lo1 if lo1 < lo0 else lo0  # Python's min(lo0, lo1)
            st[S_K] = 2.0
            fs[0], hs[0], fs[1], hs[1] = 0.0, pend_h[0], 1.0, pend_h[1]
            return EARLY
    code = _segment_rounds(p0, p1, p2, v0, v1, v2, d, st[S_H0], st[S_H1], margin, tol, skip, slack, ds, err_scale,
                           max_samples, max_rounds, split_max, reach, s_geo, lip_tab, top, step, top_index, fs, hs,
                           pend_f, pend_h, pend_pts, st, hint, cap, hm)
    if code == CERTIFIED or code == OUT_OF_BUDGET:
        low = _lower(hs[0], err_scale, h_floor)
        for i in range(1, int(st[S_K])):
            lo = _lower(hs[i], err_scale, h_floor)
            if lo < low or lo != lo:  # NaN spreads, as numpy's min
                low = lo
        st[S_LOW] = low
    return code
