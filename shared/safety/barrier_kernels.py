"""The certified truncated log-sum-exp of the fast barrier (shared.safety.barrier.SafetyBarrier).

They read the grid arguments of a shared.safety.spatial_index.SpatialIndex (`grid_args()`:
cls_lo, cls_cell, cls_dims, cls_off, cls_smax, cell_start, data, var); the per-row closed
forms and the exact minimum are in shared.safety.barrier_rows (re-exported here).

- `_barrier_kernel`: h, and the gradient and Hessian over the terms whose weight matters,
  with certified bounds on the error of all three; `_barrier_h_many`: h alone at many points;
- the gathers (shared.safety.barrier_cache._gather: rho of every splat of class k within
  cut + kappa_k of p, and the number of splats in the cells within cut + delta2 + kappa_k, the
  *local count*: a certified bound of the truncated tail that does not grow with the map, see
  shared.safety.barrier) and the trajectory cache's kernels are in shared.safety.barrier_cache;
- `_seg_dist2`: a point's squared distance to a segment (the walks near a stopping segment,
  shared.safety.curvature_kernels, take it).

The kernels do not allocate: the caller passes scratch buffers (candidate indices, rho values,
weights) and grows them when a kernel reports that it needs more room.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from shared.osutil import clear_stale_numba_cache
from shared.safety.barrier_cache import (
    C_BUILDS,
    C_CUT,
    C_DELTA,
    C_LAST,
    C_N,
    C_NBOX,
    C_Q0,
    C_VALID,
    _cache_hit,
    _gather,
    _gather_build,
    _gather_list,
    _moved_near,
)
from shared.safety.barrier_rows import _derivs_sums, _exact_min, _far_reach, _risk_min_batch
from shared.safety.risk import CENTRE_B2

# numba's cache does not see edits of the modules compiled in here
clear_stale_numba_cache(__file__, ("shared.safety.barrier_cache", "shared.safety.barrier_rows",
                                   "shared.safety.cell_kernels", "shared.safety.risk"))

__all__ = ["_barrier_h_many", "_barrier_kernel", "_exact_min", "_risk_min_batch", "_seg_dist2"]

RES_SIZE = 20  # the kernel's result vector (see _barrier_kernel)


@numba.njit(cache=True, inline="always")
def _term_bounds(m: float, s: float, sg: float, c: float) -> tuple[float, float]:
    """Bounds on |grad rho_i| and ||hess rho_i||_2 of a splat at distance m whose s_i >= s and
    largest scale <= sg (shared.safety.barrier's docstring derives them)."""
    if not (m > 0.0):
        return np.inf, np.inf
    g = 1.0 + c * sg / m
    if not (s > 0.0):
        return g, np.inf
    hb = 1.0 / m + c * (2.0 * sg * sg / (m * m * s) + 4.0 * sg / (m * m))
    return g, hb


@numba.njit(cache=True, inline="always")
def _at_centre(p0: float, p1: float, p2: float, data: np.ndarray, j: int) -> bool:  # data [N, 9]
    """Whether p is at row j's centre: _rho_row's b, in its float order, below CENTRE_B2."""
    w0 = data[j, 0] - p0
    w1 = data[j, 1] - p1
    w2 = data[j, 2] - p2
    at: bool = w0 * w0 + w1 * w1 + w2 * w2 < CENTRE_B2
    return at


@numba.njit(cache=True)
def _count_centres(p0: float, p1: float, p2: float, n: int, idx: np.ndarray, rho: np.ndarray,  # [cap] x 2
                   data: np.ndarray, lim: float) -> int:  # [N, 9]
    """The gathered terms t < n at a splat's centre, among those with rho[t] <= lim."""
    k = 0
    for t in range(n):
        if rho[t] <= lim and _at_centre(p0, p1, p2, data, idx[t]):
            k += 1
    return k


@numba.njit(cache=True)
def _keep_terms(p0: float, p1: float, p2: float, n: int, idx: np.ndarray, rho: np.ndarray,  # [cap] x 2
                ew: np.ndarray, data: np.ndarray, thr: float, lim: float,  # [cap], [N, 9]
                W: float) -> tuple[int, float, float, float]:
    """_barrier_kernel's pass that moves the terms kept in the derivatives to the front of idx and ew:
    the terms lighter than thr, and those at a splat's centre (which have rho <= lim; lim = -inf where
    none is), are left out, their weight added to W. -> (n kept, their weight, W, the smallest rho left
    out by weight)."""
    n_d = 0
    Sd = 0.0
    rho_drop = np.inf
    for t in range(n):
        e = ew[t]
        if rho[t] <= lim and _at_centre(p0, p1, p2, data, idx[t]):
            W += e
            continue
        if e < thr:
            W += e
            rho_drop = min(rho_drop, rho[t])
            continue
        idx[n_d] = idx[t]
        ew[n_d] = e
        n_d += 1
        Sd += e
    return n_d, Sd, W, rho_drop


@numba.njit(cache=True)
def _barrier_kernel(p0: float, p1: float, p2: float, cut: float, beta: float, c: float, r_v: float,
                    tol: float, h_floor: float, n_total: int, delta2: float, deriv_tol: float,
                    s_lo: float, sg_max: float,
                    cls_lo: np.ndarray, cls_cell: np.ndarray, cls_dims: np.ndarray,  # [K, 3], [K], [K, 3]
                    cls_off: np.ndarray, cls_smax: np.ndarray,  # [K], [K]
                    cell_start: np.ndarray, data: np.ndarray, var: np.ndarray,  # CSR, [N, 9], [N]
                    lo: np.ndarray, hi: np.ndarray, kap_min: float,  # lo, hi [3]
                    idx: np.ndarray, rho: np.ndarray, ew: np.ndarray, res: np.ndarray,  # [cap] x 3, [RES_SIZE]
                    crows: np.ndarray, ckap: np.ndarray, cst: np.ndarray,  # the trajectory cache: barrier_cache
                    derivs: bool = True) -> None:
    """Certified h_s at p. Writes into res [RES_SIZE]: h, grad (3), hess (6, upper), rho_min,
    n_evaluated, error bound of h, the smallest cut that would have sufficed, n terms in the
    derivatives, status (1 ok, -n: the scratch buffers need n entries, 0: no convergence),
    then the bounds on |grad - grad h_s| and ||hess - hess h_s||_2. derivs=False: grad and hess
    are left 0 (h alone, the same h)."""
    reach = _far_reach(p0, p1, p2, lo, hi)
    step = max(cls_cell[0], 0.05)
    cap = min(idx.shape[0], rho.shape[0], ew.shape[0])
    last0, last1, last2 = cst[C_LAST], cst[C_LAST + 1], cst[C_LAST + 2]  # restored when the buffers must grow
    near = _moved_near(p0, p1, p2, cst)
    for _ in range(200):
        mode = _cache_hit(p0, p1, p2, cut, cst, near)
        if mode == 1:
            n, rmin = _gather_list(p0, p1, p2, cut, c, r_v, data, var, crows, ckap, int(cst[C_N]), idx, rho)
            n_box = int(cst[C_NBOX])
        elif mode == 2:  # rebuild around p: cut_c = cut + 2 delta + 1e-3 (a warm start's cut after a move <= delta)
            dl = cst[C_DELTA]
            cst[C_VALID] = 0.0
            n, n_box, rmin, n_c = _gather_build(p0, p1, p2, cut, 3.0 * dl + 1e-3, delta2, c, r_v, cls_lo, cls_cell,
                                                cls_dims, cls_off, cls_smax, cell_start, data, var, idx, rho,
                                                crows, ckap)
            if n_c > min(crows.shape[0], ckap.shape[0]) or n > cap:  # grow, and rebuild on the retry
                cst[C_LAST], cst[C_LAST + 1], cst[C_LAST + 2] = last0, last1, last2
                res[15] = -float(max(n, n_c))
                return
            cst[C_Q0], cst[C_Q0 + 1], cst[C_Q0 + 2] = p0, p1, p2
            cst[C_CUT], cst[C_N], cst[C_NBOX], cst[C_VALID] = cut + 2.0 * dl + 1e-3, n_c, n_box, 1.0
            cst[C_BUILDS] += 1.0
        else:
            n, n_box, rmin = _gather(p0, p1, p2, cut, delta2, c, r_v, cls_lo, cls_cell, cls_dims, cls_off,
                                     cls_smax, cell_start, data, var, idx, rho)
        everything = cut + kap_min > reach  # every splat was within reach
        if n > cap:  # the retry after growing takes the same path (the cache is kept: _Scratch.grow)
            cst[C_LAST], cst[C_LAST + 1], cst[C_LAST + 2] = last0, last1, last2
            res[15] = -float(n)
            return
        if n == 0:
            if everything:  # all rho >= cut: raise the cut to the minimum found
                best = _exact_min(p0, p1, p2, cut, step, c, r_v, cls_lo, cls_cell, cls_dims, cls_off,
                                  cls_smax, cell_start, data, var, lo, hi, kap_min)[0]
                cut = best + 1e-9 + abs(best) * 1e-12
            else:
                cut += step
                step *= 2.0
            continue
        S = 0.0
        for t in range(n):
            e = math.exp(-beta * (rho[t] - rmin))
            ew[t] = e
            S += e
        log_s = math.log(S)
        h = rmin - log_s / beta
        # the tail: (n_box - n) splats with rho >= cut, (N - n_box) with rho >= cut + delta2
        n_loc = float(n_box - n) + float(n_total - n_box) * math.exp(-beta * delta2)
        log_tol = math.log(tol * max(abs(h), h_floor))
        if n_loc > 0.0:
            log_base = math.log(n_loc) - log_s - math.log(beta)
            log_bound = log_base - beta * (cut - rmin)
        else:
            log_base = -np.inf
            log_bound = -np.inf
        cut_need = rmin + (log_base - log_tol) / beta
        if not (log_bound <= log_tol or n_loc == 0.0):
            cut = max(cut_need + 1e-6, cut + 1e-6)
            continue
        tail = n_loc * math.exp(-beta * (cut - rmin)) if n_loc > 0.0 else 0.0  # in units of exp(-beta rmin)
        G0 = G1 = G2 = 0.0
        A00 = A01 = A02 = A11 = A12 = A22 = 0.0
        B00 = B01 = B02 = B11 = B12 = B22 = 0.0
        Sd = 0.0
        W = tail  # the weight left out of the derivative sums (the tail's bound included)
        g_drop, h_drop = 0.0, 0.0
        n_d = 0
        if derivs:
            if tail > 0.0:  # the tail's terms: m >= cut + r_v + c s_lo
                g_drop, h_drop = _term_bounds(cut + r_v + c * s_lo, s_lo, sg_max, c)
            budget = deriv_tol * S - tail  # terms lighter than budget / n are left out of the derivatives
            thr = budget / n if budget > 0.0 else 0.0
            rho_drop = np.inf  # the smallest rho left out
            # a term at a splat's centre has no derivative: left out, its weight in W, its bounds inf.
            # Its rho is <= -r_v (shared.safety.risk's convention), so above that no row is read.
            n_ctr = _count_centres(p0, p1, p2, n, idx, rho, data, -r_v) if rmin <= -r_v else 0
            if n_ctr > 0 or thr > 0.0:  # the included terms move to the front of idx and ew (neither is read later)
                if n_ctr > 0:
                    g_drop, h_drop = np.inf, np.inf
                # lim -inf: no term is at a centre (rho is finite), the centre test is never made
                n_d, Sd, W, rho_drop = _keep_terms(p0, p1, p2, n, idx, rho, ew, data, thr,
                                                   -r_v if n_ctr > 0 else -np.inf, W)
            else:  # all of them (the rule near surfaces, where the tail outweighs deriv_tol): Sd is S, same order
                n_d = n
                Sd = S
            # their sums, vectorised (shared.safety.barrier_rows._derivs_sums)
            r = _derivs_sums(c, idx[:n_d], ew[:n_d], data, var, p0, p1, p2)
            G0, G1, G2, A00, A01, A02, A11, A12, A22 = r[0], r[1], r[2], r[3], r[4], r[5], r[6], r[7], r[8]
            B00, B01, B02, B11, B12, B22 = r[9], r[10], r[11], r[12], r[13], r[14]
            if rho_drop < np.inf:  # the left-out terms: m = rho + r_v + c s >= rho_drop + r_v + c s_lo
                gb, hb = _term_bounds(rho_drop + r_v + c * s_lo, s_lo, sg_max, c)
                g_drop = max(g_drop, gb)
                h_drop = max(h_drop, hb)
        res[0] = h
        if n_d > 0:
            G0 /= Sd
            G1 /= Sd
            G2 /= Sd
            A00, A01, A02, A11, A12, A22 = A00 / Sd, A01 / Sd, A02 / Sd, A11 / Sd, A12 / Sd, A22 / Sd
            B00, B01, B02, B11, B12, B22 = B00 / Sd, B01 / Sd, B02 / Sd, B11 / Sd, B12 / Sd, B22 / Sd
            # the derivatives' certified error (see shared.safety.barrier's docstring)
            delta = W / (Sd + W)
            g_norm = math.sqrt(G0 * G0 + G1 * G1 + G2 * G2)
            a_norm = math.sqrt(A00 * A00 + A11 * A11 + A22 * A22 + 2.0 * (A01 * A01 + A02 * A02 + A12 * A12))
            b_norm = B00 + B11 + B22
            e_g = delta * (g_drop + g_norm) if delta > 0.0 else 0.0
            e_h = (delta * (h_drop + a_norm) + beta * (delta * (g_drop * g_drop + b_norm)
                                                        + e_g * (2.0 * g_norm + e_g))) if delta > 0.0 else 0.0
        elif W > 0.0:  # every term was at a centre: no derivative at all
            e_g = np.inf
            e_h = np.inf
        else:
            e_g = 0.0
            e_h = 0.0
        res[1] = G0
        res[2] = G1
        res[3] = G2
        res[4] = A00 - beta * (B00 - G0 * G0)
        res[5] = A01 - beta * (B01 - G0 * G1)
        res[6] = A02 - beta * (B02 - G0 * G2)
        res[7] = A11 - beta * (B11 - G1 * G1)
        res[8] = A12 - beta * (B12 - G1 * G2)
        res[9] = A22 - beta * (B22 - G2 * G2)
        res[10] = rmin
        res[11] = n
        res[12] = math.exp(log_bound) if log_bound > -700.0 else 0.0
        res[13] = cut_need if n_loc > 0.0 else cut
        res[14] = n_d
        res[15] = 1.0
        res[16] = e_g
        res[17] = e_h
        return
    res[15] = 0.0  # did not converge


@numba.njit(cache=True)
def _barrier_h_many(pts: np.ndarray, out: np.ndarray, hint: np.ndarray,  # [K, 3], [K], [5]: p, cut, has
                    hint_range: float, cold0: float, cold_step: float, log_n: float,
                    beta: float, c: float, r_v: float, tol: float, h_floor: float, n_total: int, delta2: float,
                    cls_lo: np.ndarray, cls_cell: np.ndarray, cls_dims: np.ndarray,
                    cls_off: np.ndarray, cls_smax: np.ndarray,
                    cell_start: np.ndarray, data: np.ndarray, var: np.ndarray,
                    lo: np.ndarray, hi: np.ndarray, kap_min: float,
                    idx: np.ndarray, rho: np.ndarray, ew: np.ndarray, res: np.ndarray,
                    crows: np.ndarray, ckap: np.ndarray, cst: np.ndarray) -> int:
    """h_s at each point in order, as SafetyBarrier.evaluate would give it called once per point
    (the same warm start from the previous point's cut, the same cold cut after a jump), in one
    call. `hint` is read and updated in place. Returns the number of points done: fewer than K
    when the scratch buffers are too small (res[15] = -need) or the cut did not converge (0)."""
    for k in range(pts.shape[0]):
        p0, p1, p2 = pts[k, 0], pts[k, 1], pts[k, 2]
        dp = np.inf
        if hint[4] > 0.0:
            dp = math.sqrt((p0 - hint[0]) ** 2 + (p1 - hint[1]) ** 2 + (p2 - hint[2]) ** 2)
        if dp < hint_range:
            cut = hint[3] + 2.0 * dp + 1e-4
        else:
            rmin = _exact_min(p0, p1, p2, cold0, cold_step, c, r_v, cls_lo, cls_cell, cls_dims, cls_off, cls_smax,
                              cell_start, data, var, lo, hi, kap_min)[0]
            tol_abs = tol * max(abs(rmin), h_floor)
            cut = rmin + (log_n - math.log(tol_abs * beta)) / beta
        _barrier_kernel(p0, p1, p2, cut, beta, c, r_v, tol, h_floor, n_total, delta2, 1.0, 0.0, 0.0,
                        cls_lo, cls_cell, cls_dims, cls_off, cls_smax, cell_start, data, var,
                        lo, hi, kap_min, idx, rho, ew, res, crows, ckap, cst, False)
        if res[15] <= 0.0:
            return k
        out[k] = res[0]
        hint[0], hint[1], hint[2], hint[3], hint[4] = p0, p1, p2, res[13], 1.0
    n: int = pts.shape[0]
    return n


@numba.njit(cache=True)
def _seg_dist2(x0: float, x1: float, x2: float, a0: float, a1: float, a2: float,
               u0: float, u1: float, u2: float, L: float) -> float:
    """|x - q|^2 for the nearest q on the segment a + t u, t in [0, L] (u a unit vector)."""
    w0, w1, w2 = x0 - a0, x1 - a1, x2 - a2
    t = min(max(w0 * u0 + w1 * u1 + w2 * u2, 0.0), L)
    w0 -= t * u0
    w1 -= t * u1
    w2 -= t * u2
    return w0 * w0 + w1 * w1 + w2 * w2
