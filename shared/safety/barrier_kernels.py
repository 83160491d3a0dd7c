"""The numba kernels of the certified fast barrier (shared.safety.barrier.SafetyBarrier).

They read the grid arguments of a shared.safety.spatial_index.SpatialIndex (`grid_args()`:
cls_lo, cls_cell, cls_dims, cls_off, cls_smax, cell_start, data, var). A splat's row of `data`
[N, 9] is mu (3), cov6 (6: xx xy xz yy yz zz); its position variance is var[row] (a separate
array: a pos_var-only update replaces it alone).

- `_rho_row`, `_derivs_row`: rho_i(p) and its gradient and Hessian for one row, closed form
  (the scalar form of shared.safety.risk.splat_risk, which the brute force
  shared.safety.barrier.BruteForceBarrier uses over every splat);
- `_gather`, `_barrier_kernel`, `_barrier_h_many`: the certified truncated log-sum-exp (the
  cut-off argument is in shared.safety.barrier's docstring);
- `_min_scan`, `_exact_min`, `_risk_min_batch`: the exact min_i rho_i.

The kernels do not allocate: the caller passes scratch buffers (candidate indices and rho
values) and grows them when a kernel reports that it needs more room.
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True, fastmath=False, inline="always")
def _rho_row(p0: float, p1: float, p2: float, d: np.ndarray, v: np.ndarray, k: int, c: float,  # [N, 9], [N]
             r_v: float) -> float:
    w0 = d[k, 0] - p0
    w1 = d[k, 1] - p1
    w2 = d[k, 2] - p2
    b = w0 * w0 + w1 * w1 + w2 * w2
    a = (d[k, 3] * w0 * w0 + d[k, 6] * w1 * w1 + d[k, 8] * w2 * w2
         + 2.0 * (d[k, 4] * w0 * w1 + d[k, 5] * w0 * w2 + d[k, 7] * w1 * w2))
    r: float = math.sqrt(b) - c * math.sqrt(a / b + v[k]) - r_v
    return r


@numba.njit(cache=True, fastmath=False, inline="always")
def _derivs_row(p0: float, p1: float, p2: float, d: np.ndarray, v: np.ndarray, k: int,  # [N, 9], [N]
                c: float) -> tuple[float, float, float, float, float, float, float, float, float]:
    """grad rho (3) and the upper triangle of hess rho (6: 00 01 02 11 12 22), closed form
    (see shared.safety.risk), as scalars: no allocation."""
    w0 = d[k, 0] - p0
    w1 = d[k, 1] - p1
    w2 = d[k, 2] - p2
    s00, s01, s02, s11, s12, s22 = d[k, 3], d[k, 4], d[k, 5], d[k, 6], d[k, 7], d[k, 8]
    b = w0 * w0 + w1 * w1 + w2 * w2
    m = math.sqrt(b)
    sw0 = s00 * w0 + s01 * w1 + s02 * w2
    sw1 = s01 * w0 + s11 * w1 + s12 * w2
    sw2 = s02 * w0 + s12 * w1 + s22 * w2
    q = (w0 * sw0 + w1 * sw1 + w2 * sw2) / b
    s2 = q + v[k]
    s = math.sqrt(s2)
    gq0 = 2.0 * (sw0 - q * w0) / b
    gq1 = 2.0 * (sw1 - q * w1) / b
    gq2 = 2.0 * (sw2 - q * w2) / b
    hc = 0.5 / s
    g0 = -(w0 / m - c * gq0 * hc)
    g1 = -(w1 / m - c * gq1 * hc)
    g2 = -(w2 / m - c * gq2 * hc)
    f = 1.0 / (4.0 * s2 * s)

    def hij(sij: float, dij: float, wi: float, wj: float, gi: float, gj: float) -> float:
        hq = 2.0 * ((sij - dij * q) - (wi * gj + gi * wj)) / b
        hs = hq * hc - gi * gj * f
        hm = (dij - wi * wj / b) / m
        r: float = hm - c * hs
        return r

    h00 = hij(s00, 1.0, w0, w0, gq0, gq0)
    h01 = hij(s01, 0.0, w0, w1, gq0, gq1)
    h02 = hij(s02, 0.0, w0, w2, gq0, gq2)
    h11 = hij(s11, 1.0, w1, w1, gq1, gq1)
    h12 = hij(s12, 0.0, w1, w2, gq1, gq2)
    h22 = hij(s22, 1.0, w2, w2, gq2, gq2)
    return g0, g1, g2, h00, h01, h02, h11, h12, h22


@numba.njit(cache=True)
def _gather(p0: float, p1: float, p2: float, cut: float, c: float, r_v: float,
            cls_lo: np.ndarray,  # [K, 3]
            cls_cell: np.ndarray,  # [K]
            cls_dims: np.ndarray,  # [K, 3] int64
            cls_off: np.ndarray,  # [K] int64
            cls_smax: np.ndarray,  # [K]
            cell_start: np.ndarray,  # [sum_k (prod(dims_k) + 1)] int64
            data: np.ndarray,  # [N, 9]
            var: np.ndarray,  # [N]
            idx: np.ndarray,  # [cap] int64 scratch
            rho: np.ndarray,  # [cap] scratch
            store: bool) -> tuple[int, int, float]:
    """rho of every splat of class k within cut + kappa_k of p. Stores (up to len(idx)) the
    ones with rho < cut (if `store`). Returns (n with rho < cut, n evaluated, their min rho)."""
    n = 0
    n_eval = 0
    rmin = np.inf
    cap = idx.shape[0]
    for k in range(cls_lo.shape[0]):
        R = cut + c * cls_smax[k] + r_v
        if R <= 0.0:
            continue
        R2 = R * R
        h = cls_cell[k]
        d0, d1, d2 = cls_dims[k, 0], cls_dims[k, 1], cls_dims[k, 2]
        ix0 = max(0, int(math.floor((p0 - R - cls_lo[k, 0]) / h)))
        ix1 = min(d0 - 1, int(math.floor((p0 + R - cls_lo[k, 0]) / h)))
        iy0 = max(0, int(math.floor((p1 - R - cls_lo[k, 1]) / h)))
        iy1 = min(d1 - 1, int(math.floor((p1 + R - cls_lo[k, 1]) / h)))
        iz0 = max(0, int(math.floor((p2 - R - cls_lo[k, 2]) / h)))
        iz1 = min(d2 - 1, int(math.floor((p2 + R - cls_lo[k, 2]) / h)))
        if ix1 < ix0 or iy1 < iy0 or iz1 < iz0:
            continue
        off = cls_off[k]
        for ix in range(ix0, ix1 + 1):
            for iy in range(iy0, iy1 + 1):
                base = off + (ix * d1 + iy) * d2
                for j in range(cell_start[base + iz0], cell_start[base + iz1 + 1]):
                    e0 = data[j, 0] - p0
                    e1 = data[j, 1] - p1
                    e2 = data[j, 2] - p2
                    if e0 * e0 + e1 * e1 + e2 * e2 < R2:
                        r = _rho_row(p0, p1, p2, data, var, j, c, r_v)
                        n_eval += 1
                        if r < cut:
                            if store and n < cap:
                                idx[n] = j
                                rho[n] = r
                            n += 1
                            if r < rmin:
                                rmin = r
    return n, n_eval, rmin


@numba.njit(cache=True)
def _min_scan(p0: float, p1: float, p2: float, cut: float, c: float, r_v: float,
              cls_lo: np.ndarray, cls_cell: np.ndarray, cls_dims: np.ndarray,  # [K, 3], [K], [K, 3]
              cls_off: np.ndarray, cls_smax: np.ndarray,  # [K], [K]
              cell_start: np.ndarray, data: np.ndarray, var: np.ndarray) -> tuple[float, int]:  # [N, 9], [N]
    """min rho over the splats of class k within min(cut, best) + kappa_k (best: the running
    minimum). Exact whenever the result is <= cut. Returns (min, n evaluated)."""
    best = np.inf
    n_eval = 0
    for k in range(cls_lo.shape[0]):
        R = min(cut, best) + c * cls_smax[k] + r_v
        if R <= 0.0:
            continue
        h = cls_cell[k]
        d0, d1, d2 = cls_dims[k, 0], cls_dims[k, 1], cls_dims[k, 2]
        ix0 = max(0, int(math.floor((p0 - R - cls_lo[k, 0]) / h)))
        ix1 = min(d0 - 1, int(math.floor((p0 + R - cls_lo[k, 0]) / h)))
        iy0 = max(0, int(math.floor((p1 - R - cls_lo[k, 1]) / h)))
        iy1 = min(d1 - 1, int(math.floor((p1 + R - cls_lo[k, 1]) / h)))
        iz0 = max(0, int(math.floor((p2 - R - cls_lo[k, 2]) / h)))
        iz1 = min(d2 - 1, int(math.floor((p2 + R - cls_lo[k, 2]) / h)))
        if ix1 < ix0 or iy1 < iy0 or iz1 < iz0:
            continue
        off = cls_off[k]
        kap = c * cls_smax[k] + r_v
        for ix in range(ix0, ix1 + 1):
            for iy in range(iy0, iy1 + 1):
                base = off + (ix * d1 + iy) * d2
                for j in range(cell_start[base + iz0], cell_start[base + iz1 + 1]):
                    e0 = data[j, 0] - p0
                    e1 = data[j, 1] - p1
                    e2 = data[j, 2] - p2
                    Rk = min(cut, best) + kap  # shrinks as best improves
                    if e0 * e0 + e1 * e1 + e2 * e2 < Rk * Rk:
                        r = _rho_row(p0, p1, p2, data, var, j, c, r_v)
                        n_eval += 1
                        if r < best:
                            best = r
    return best, n_eval


@numba.njit(cache=True)
def _far_reach(p0: float, p1: float, p2: float, lo: np.ndarray, hi: np.ndarray) -> float:  # lo, hi [3]
    """Largest distance from p to the box [lo, hi] (all splat centres lie in it)."""
    s = 0.0
    for a, v in enumerate((p0, p1, p2)):
        t = max(abs(v - lo[a]), abs(v - hi[a]))
        s += t * t
    return math.sqrt(s)


@numba.njit(cache=True)
def _exact_min(p0: float, p1: float, p2: float, cut0: float, step0: float, c: float, r_v: float,
               cls_lo: np.ndarray, cls_cell: np.ndarray, cls_dims: np.ndarray,  # [K, 3], [K], [K, 3]
               cls_off: np.ndarray, cls_smax: np.ndarray,  # [K], [K]
               cell_start: np.ndarray, data: np.ndarray, var: np.ndarray,  # CSR starts, [N, 9], [N]
               lo: np.ndarray, hi: np.ndarray, kap_min: float) -> tuple[float, int]:  # lo, hi [3]
    cut = cut0
    step = step0
    reach = _far_reach(p0, p1, p2, lo, hi)
    n_tot = 0
    for _ in range(200):
        best, n_eval = _min_scan(p0, p1, p2, cut, c, r_v, cls_lo, cls_cell, cls_dims, cls_off, cls_smax,
                                 cell_start, data, var)
        n_tot += n_eval
        if best <= cut or cut + kap_min > reach:
            return best, n_tot
        if best < np.inf:
            cut = best
        else:
            cut += step
            step *= 2.0
    return best, n_tot


@numba.njit(cache=True, nogil=True)  # nogil: a big risk query must not stall the per-state path
def _risk_min_batch(pts: np.ndarray, out: np.ndarray,  # [K, 3], [K]
                    cut0: float, step0: float, c: float, r_v: float,
                    cls_lo: np.ndarray, cls_cell: np.ndarray, cls_dims: np.ndarray,
                    cls_off: np.ndarray, cls_smax: np.ndarray, cell_start: np.ndarray, data: np.ndarray,
                    var: np.ndarray, lo: np.ndarray, hi: np.ndarray, kap_min: float) -> None:
    for i in range(pts.shape[0]):
        out[i] = _exact_min(pts[i, 0], pts[i, 1], pts[i, 2], cut0, step0, c, r_v, cls_lo, cls_cell,
                            cls_dims, cls_off, cls_smax, cell_start, data, var, lo, hi, kap_min)[0]


@numba.njit(cache=True)
def _barrier_kernel(p0: float, p1: float, p2: float, cut: float, beta: float, c: float, r_v: float,
                    tol: float, h_floor: float, n_total: int,
                    cls_lo: np.ndarray, cls_cell: np.ndarray, cls_dims: np.ndarray,  # [K, 3], [K], [K, 3]
                    cls_off: np.ndarray, cls_smax: np.ndarray,  # [K], [K]
                    cell_start: np.ndarray, data: np.ndarray, var: np.ndarray,  # CSR, [N, 9], [N]
                    lo: np.ndarray, hi: np.ndarray, kap_min: float,  # lo, hi [3]
                    idx: np.ndarray, rho: np.ndarray, res: np.ndarray,  # [cap], [cap], [16]
                    derivs: bool = True) -> None:
    """Certified h_s at p. Writes into res [16]: h, grad (3), hess (6, upper), rho_min,
    n_evaluated, error bound, the smallest cut that would have sufficed, status
    (1 ok, -n: the scratch buffers need n entries). derivs=False: grad and hess are left 0
    (h alone, the same h: it is summed before them)."""
    reach = _far_reach(p0, p1, p2, lo, hi)
    step = max(cls_cell[0], 0.05)
    cap = idx.shape[0]
    for _ in range(200):
        n, n_eval, rmin = _gather(p0, p1, p2, cut, c, r_v, cls_lo, cls_cell, cls_dims, cls_off, cls_smax,
                                  cell_start, data, var, idx, rho, True)
        everything = cut + kap_min > reach  # every splat was within reach
        if n > cap:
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
            S += math.exp(-beta * (rho[t] - rmin))
        log_s = math.log(S)
        h = rmin - log_s / beta
        n_out = n_total - n
        log_tol = math.log(tol * max(abs(h), h_floor))
        if n_out > 0:
            log_base = math.log(float(n_out)) - log_s - math.log(beta)
            log_bound = log_base - beta * (cut - rmin)
        else:
            log_base = -np.inf
            log_bound = -np.inf
        cut_need = rmin + (log_base - log_tol) / beta
        if log_bound <= log_tol or n_out == 0:
            G0 = G1 = G2 = 0.0
            A00 = A01 = A02 = A11 = A12 = A22 = 0.0
            B00 = B01 = B02 = B11 = B12 = B22 = 0.0
            for t in range(n if derivs else 0):
                e = math.exp(-beta * (rho[t] - rmin))
                g0, g1, g2, h00, h01, h02, h11, h12, h22 = _derivs_row(p0, p1, p2, data, var, idx[t], c)
                G0 += e * g0
                G1 += e * g1
                G2 += e * g2
                A00 += e * h00
                A01 += e * h01
                A02 += e * h02
                A11 += e * h11
                A12 += e * h12
                A22 += e * h22
                B00 += e * g0 * g0
                B01 += e * g0 * g1
                B02 += e * g0 * g2
                B11 += e * g1 * g1
                B12 += e * g1 * g2
                B22 += e * g2 * g2
            G0 /= S
            G1 /= S
            G2 /= S
            res[0] = h  # (derivs False: the sums above are empty, so grad and hess come out 0)
            res[1] = G0
            res[2] = G1
            res[3] = G2
            res[4] = A00 / S - beta * (B00 / S - G0 * G0)
            res[5] = A01 / S - beta * (B01 / S - G0 * G1)
            res[6] = A02 / S - beta * (B02 / S - G0 * G2)
            res[7] = A11 / S - beta * (B11 / S - G1 * G1)
            res[8] = A12 / S - beta * (B12 / S - G1 * G2)
            res[9] = A22 / S - beta * (B22 / S - G2 * G2)
            res[10] = rmin
            res[11] = n_eval
            res[12] = math.exp(log_bound) if log_bound > -700.0 else 0.0
            res[13] = cut_need if n_out > 0 else cut
            res[15] = 1.0
            return
        cut = max(cut_need + 1e-6, cut + 1e-6)
    res[15] = 0.0  # did not converge


@numba.njit(cache=True)
def _barrier_h_many(pts: np.ndarray, out: np.ndarray, hint: np.ndarray,  # [K, 3], [K], [5]: p, cut, has
                    hint_range: float, cold0: float, cold_step: float, log_n: float,
                    beta: float, c: float, r_v: float, tol: float, h_floor: float, n_total: int,
                    cls_lo: np.ndarray, cls_cell: np.ndarray, cls_dims: np.ndarray,
                    cls_off: np.ndarray, cls_smax: np.ndarray,
                    cell_start: np.ndarray, data: np.ndarray, var: np.ndarray,
                    lo: np.ndarray, hi: np.ndarray, kap_min: float,
                    idx: np.ndarray, rho: np.ndarray, res: np.ndarray) -> int:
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
        _barrier_kernel(p0, p1, p2, cut, beta, c, r_v, tol, h_floor, n_total, cls_lo, cls_cell, cls_dims,
                        cls_off, cls_smax, cell_start, data, var, lo, hi, kap_min, idx, rho, res, False)
        if res[15] <= 0.0:
            return k
        out[k] = res[0]
        hint[0], hint[1], hint[2], hint[3], hint[4] = p0, p1, p2, res[13], 1.0
    n: int = pts.shape[0]
    return n
