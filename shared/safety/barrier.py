"""The safety barrier h_s(p) = -(1/beta) log sum_i exp(-beta rho_i(p)) (paper eq. 13).

Two evaluators with one interface, `.evaluate(p) -> BarrierValue` and `.risk_min(points)`:

- `BruteForceBarrier`: every splat, float64 numpy (shared.safety.risk). The reference.
- `SafetyBarrier`: splats sorted into *size classes*, each with its own uniform grid, built
  once per map (`SpatialIndex`), and a *certified* cutoff.

Why size classes. rho_i(p) = |mu_i - p| - c_eps s_i(p) - r_v with
s_i(p) = sqrt(u^T Sigma_i u + sigma_i^2) <= s_max,i = sqrt(lambda_max(Sigma_i) + sigma_i^2), so

    rho_i(p) >= |mu_i - p| - kappa_i,     kappa_i = c_eps s_max,i + r_v.

Trained maps have heavy-tailed sizes (the donut x20: s_max median 5 cm, max 68 cm); one
global kappa from the largest splat would force every splat within R + 1.3 m to be
evaluated. Class k holds the splats whose largest scale is in a factor-2 bin (the geometry
alone decides the classes, so a pos_var update keeps them) and has its own
kappa_k = c_eps max_{i in k} s_max,i + r_v. For a cut-off level `cut` (in units of rho), the
evaluator gathers class k inside the ball |mu - p| < cut + kappa_k; every splat it does not
gather, and every gathered one with rho_i >= cut, has rho_i >= cut. With N_out of those,
their total weight is T <= N_out exp(-beta cut), and since adding terms only lowers h,

    h_near - T / (beta S_near) <= h_s <= h_near,     S_near = sum_{rho_i < cut} exp(-beta rho_i).

`cut` is raised until T / (beta S_near) <= tol * max(|h_near|, h_floor) (tol = 1e-9 by
default); the splats with rho_i < cut get exact weights, gradients and Hessians, so the
gradient and Hessian are those of h_near (checked against the brute force in the tests).

`risk_min` (exact min_i rho_i) uses the same classes: any splat of class k with
rho_i < r has |mu_i - p| < r + kappa_k, so scanning each class within best + kappa_k
(best = the smallest rho found so far) finds the exact minimum. It is batched over points
in one numba call.

The numba kernels do not allocate: scratch buffers (candidate indices and rho values) are
kept per thread and grown when a kernel reports that it needs more room.
"""

from __future__ import annotations

import copy
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import numba
import numpy as np

from shared.maps.splatmap import SplatMap
from shared.safety.risk import avar_coeff, log_sum_exp_min, map_covariance_upper, splat_risk

H_FLOOR = 1e-3  # [m] the relative tolerance is taken w.r.t. max(|h|, H_FLOOR)
CLASS_FACTOR = 2.0  # size classes: s_max bins of this ratio
HINT_RANGE = 0.1  # [m] a warm start is used for moves shorter than this
_MAX_CELLS_PER_SPLAT = 8  # a class grid has at most this many cells per splat (+ 64)


@dataclass(frozen=True)
class BarrierValue:
    h: float  # h_s(p) [m]
    grad: np.ndarray  # [3] grad_p h_s
    hess: np.ndarray  # [3, 3] hess_p h_s
    rho_min: float  # min_i rho_i(p) among the evaluated splats [m] (= the exact min when certified)
    n_evaluated: int  # splats whose rho was computed
    error_bound: float  # certified bound on |h - h_exact| [m] (0 for brute force)


def _pos_var64(splat_map: SplatMap) -> np.ndarray:
    """pos_var [N] as float64 (zeros when the map has none)."""
    return np.zeros(len(splat_map)) if splat_map.pos_var is None else splat_map.pos_var.astype(np.float64)


class BruteForceBarrier:
    """h_s over all N splats, float64. O(N) per call: the reference for everything fast."""

    def __init__(self, splat_map: SplatMap, eps: float, beta: float, r_v: float) -> None:
        if len(splat_map) == 0:
            raise ValueError("splat_map: the map has no splats")
        self.eps, self.beta, self.r_v = float(eps), float(beta), float(r_v)
        avar_coeff(eps)  # validates eps
        self.means = splat_map.means.astype(np.float64)
        self.covs = splat_map.covariances
        self.pos_var = None if splat_map.pos_var is None else splat_map.pos_var.astype(np.float64)
        self.n_splats = len(splat_map)

    def rho(self, p: np.ndarray) -> np.ndarray:
        return splat_risk(p, self.means, self.covs, self.pos_var, self.eps, self.r_v, derivatives=False)

    def evaluate(self, p: np.ndarray) -> BarrierValue:
        rho, grad, hess = splat_risk(p, self.means, self.covs, self.pos_var, self.eps, self.r_v)
        h, g, H = log_sum_exp_min(rho, grad, hess, self.beta)
        return BarrierValue(h, g, H, float(rho.min()), self.n_splats, 0.0)

    def h(self, p: np.ndarray) -> float:
        return log_sum_exp_min(self.rho(p), None, None, self.beta)[0]

    def risk_min(self, points: np.ndarray) -> np.ndarray:
        return np.array([self.rho(p).min() for p in np.atleast_2d(points)])


# ----------------------------------------------------------------------------------------
# numba kernels. A splat's row of `geo` [N, 9] is mu (3), cov6 (6: xx xy xz yy yz zz); its
# position variance is var[row] (a separate array: a pos_var-only update replaces it alone).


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


_STRUCTURE = ("cell_start", "data", "order", "s_geo_rows", "cls_lo", "cls_cell", "cls_dims", "cls_off", "cls_count",
              "lo_all", "hi_all")  # what depends on the geometry only (means, quaternions, log-scales)


class SpatialIndex:
    """Splat data in size classes, each in its own uniform grid (CSR layout), built once per
    map geometry and shared by barriers with other parameters (`SafetyBarrier.from_index`).

    Two parts:

    - the *structure*, a function of the geometry only (means, quaternions, log-scales): the
      classes, their grids, the row order, and `data` [N, 9] (mu, cov6 per row). Class k
      holds the splats whose largest scale s_geo lies in [s0 f^k, s0 f^(k+1)) (f =
      CLASS_FACTOR, s0 the smallest s_geo); its grid's cell is matched to the class (its
      splat spacing, and at least 2 x its largest s_geo), capped at `_MAX_CELLS_PER_SPLAT`
      cells per splat. `cell_size` (optional) fixes the cell of the finest class.
    - the *variance part*: `var` [N] (pos_var per row) and `cls_smax` [K], the largest
      s_max = sqrt(s_geo^2 + pos_var) in each class (the kernels' kappa_k; any upper bound on
      a class's s_max keeps the cut certified, this is the tightest).

    The map store's belief updates change pos_var only, so `updated(map)` keeps the structure
    when the geometry is the same and recomputes the variance part (O(N), tens of ms at 6M
    splats); the result is the same index, array for array, as one built from scratch
    (tests/safety/test_barrier_update.py).
    """

    def __init__(self, splat_map: SplatMap, cell_size: float | None = None,
                 class_factor: float = CLASS_FACTOR) -> None:
        if len(splat_map) == 0:
            raise ValueError("splat_map: the map has no splats")
        if not class_factor > 1.0:
            raise ValueError(f"class_factor: expected a ratio > 1, got {class_factor}")
        self.cell_size_arg = cell_size
        self.class_factor = float(class_factor)
        means = splat_map.means.astype(np.float64)
        cov6 = map_covariance_upper(splat_map.quats, splat_map.log_scales)
        s_geo = np.exp(splat_map.log_scales.max(axis=1).astype(np.float64))  # = scales.max(axis=1)
        n = len(means)
        self.lo_all = means.min(axis=0)
        self.hi_all = means.max(axis=0)
        s0 = max(float(s_geo.min()), 1e-9)
        cls = np.floor(np.log(np.maximum(s_geo, s0) / s0) / math.log(class_factor) + 1e-12).astype(np.int64)
        present = np.unique(cls)
        los: list[np.ndarray] = []
        cells: list[float] = []
        dims: list[np.ndarray] = []
        offs: list[int] = []
        counts: list[np.ndarray] = []
        orders: list[np.ndarray] = []
        total_cells = 0
        for j, k in enumerate(present):
            sel = np.flatnonzero(cls == k)
            m = means[sel]
            lo, hi = m.min(axis=0), m.max(axis=0)
            ext = np.maximum(hi - lo, 1e-6)
            smk = float(s_geo[sel].max())
            if j == 0 and cell_size is not None:
                h = float(cell_size)
            else:
                spacing = (np.prod(np.maximum(ext, 2.0 * smk)) / len(sel)) ** (1.0 / 3.0)
                h = max(2.0 * smk, spacing, float(ext.max()) / 1024.0)
            while True:
                d = np.maximum(np.ceil(ext / h).astype(np.int64) + 1, 1)
                if np.prod(d) <= _MAX_CELLS_PER_SPLAT * len(sel) + 64:
                    break
                h *= 1.25
            ijk = np.clip(((m - lo) / h).astype(np.int64), 0, d - 1)
            flat = (ijk[:, 0] * d[1] + ijk[:, 1]) * d[2] + ijk[:, 2]
            order = np.argsort(flat, kind="stable")
            cnt = np.bincount(flat, minlength=int(np.prod(d)))
            los.append(lo - 1e-9)
            cells.append(h)
            dims.append(d)
            offs.append(total_cells + len(offs))  # each class's CSR has prod(d) + 1 entries
            counts.append(cnt)
            orders.append(sel[order])
            total_cells += int(np.prod(d))
        perm = np.concatenate(orders)
        # CSR: cell_start[off_k + c] is the first row (in `data`) of cell c of class k
        cs = []
        row0 = 0
        for cnt in counts:
            cs.append(row0 + np.concatenate([[0], np.cumsum(cnt)]))
            row0 += int(cnt.sum())
        self.cell_start = np.ascontiguousarray(np.concatenate(cs).astype(np.int64))
        data = np.empty((n, 9))
        data[:, :3] = means[perm]
        del means
        data[:, 3:] = cov6[perm]
        del cov6
        self.data = data
        self.order = perm  # data row r is splat order[r] of the map
        self.s_geo_rows = s_geo[perm]  # the largest scale of each row [m]
        self.cls_lo = np.ascontiguousarray(np.array(los, dtype=np.float64).reshape(-1, 3))
        self.cls_cell = np.array(cells, dtype=np.float64)
        self.cls_dims = np.ascontiguousarray(np.array(dims, dtype=np.int64).reshape(-1, 3))
        self.cls_off = np.array(offs, dtype=np.int64)
        self.cls_count = np.array([len(o) for o in orders], dtype=np.int64)
        self._geometry = _geometry_of(splat_map)
        self._set_var(_pos_var64(splat_map))

    @classmethod
    def _from_structure(cls, splat_map: SplatMap, meta: dict[str, Any], arrays: dict[str, np.ndarray]
                        ) -> SpatialIndex:
        """An index whose structure arrays are given (shared_index: memory-mapped from a file)."""
        n = len(splat_map)
        if int(meta["n_splats"]) != n:
            raise ValueError(f"index: {meta['n_splats']} splats, the map has {n}")
        self = cls.__new__(cls)
        self.cell_size_arg = None
        self.class_factor = CLASS_FACTOR
        for k in _ROWS:
            setattr(self, k, arrays[k])
        dt = {"cls_dims": np.int64, "cls_off": np.int64, "cls_count": np.int64}
        for k in _CLS_META:
            setattr(self, k, np.ascontiguousarray(np.array(meta[k], dtype=dt.get(k, np.float64))))
        self.cls_lo = self.cls_lo.reshape(-1, 3)
        self.cls_dims = self.cls_dims.reshape(-1, 3)
        k_cls = len(self.cls_cell)
        ok = (self.data.shape == (n, 9) and self.order.shape == (n,) and self.s_geo_rows.shape == (n,)
              and self.cls_lo.shape == (k_cls, 3) and self.cls_dims.shape == (k_cls, 3)
              and len(self.cls_off) == k_cls and len(self.cls_count) == k_cls and int(self.cls_count.sum()) == n
              and len(self.cell_start) == int(np.prod(self.cls_dims, axis=1).sum()) + k_cls)
        if not ok:
            raise ValueError("index: the structure arrays do not fit together")
        self._geometry = _geometry_of(splat_map)
        self._set_var(_pos_var64(splat_map))
        return self

    def _set_var(self, pos_var: np.ndarray) -> None:
        """The variance part from pos_var [N] (float64, map order)."""
        self.var = np.ascontiguousarray(pos_var[self.order])
        starts = np.concatenate([[0], np.cumsum(self.cls_count)[:-1]])
        s_rows = np.sqrt(self.s_geo_rows ** 2 + self.var)
        self.cls_smax = np.maximum.reduceat(s_rows, starts)
        self.s_max = float(self.cls_smax.max())

    # -- the geometry and pos_var-only updates ----------------------------------------------
    def same_geometry(self, splat_map: SplatMap) -> bool:
        """Whether `splat_map` has the geometry this index was built from (bitwise)."""
        return _same_geometry(self._geometry, _geometry_of(splat_map))

    def with_pos_var(self, pos_var: np.ndarray | None) -> SpatialIndex:
        """This index's structure (shared, not copied) with another pos_var [N] (map order)."""
        pv = np.zeros(self.n_splats) if pos_var is None else np.asarray(pos_var, dtype=np.float64)
        if pv.shape != (self.n_splats,):
            raise ValueError(f"pos_var: expected [{self.n_splats}], got {list(pv.shape)}")
        out = copy.copy(self)
        out._set_var(pv)
        return out

    def updated(self, splat_map: SplatMap) -> SpatialIndex:
        """The index of `splat_map`: the structure kept when only pos_var differs, else a new one."""
        if self.same_geometry(splat_map):
            return self.with_pos_var(splat_map.pos_var)
        return SpatialIndex(splat_map, self.cell_size_arg, self.class_factor)

    # -- views ---------------------------------------------------------------------------
    @property
    def n_splats(self) -> int:
        return int(self.data.shape[0])

    @property
    def n_classes(self) -> int:
        return len(self.cls_cell)

    @property
    def cell(self) -> float:
        """The finest class's cell [m]."""
        return float(self.cls_cell[0])

    @property
    def diameter(self) -> float:
        return float(np.linalg.norm(np.maximum(self.hi_all - self.lo_all, 1e-6)))

    @property
    def nbytes(self) -> int:
        """Bytes of the index arrays (what a query reads), the permutation included."""
        return int(sum(getattr(self, k).nbytes for k in _STRUCTURE) + self.var.nbytes + self.cls_smax.nbytes)

    def grid_args(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                 np.ndarray]:
        """(cls_lo, cls_cell, cls_dims, cls_off, cls_smax, cell_start, data, var): the kernels' grid arguments."""
        return (self.cls_lo, self.cls_cell, self.cls_dims, self.cls_off, self.cls_smax, self.cell_start,
                self.data, self.var)

    def kappas(self, c: float, r_v: float) -> np.ndarray:
        """kappa_k = c_eps s_max,k + r_v per class: rho_i >= |mu_i - p| - kappa_k in class k."""
        return c * self.cls_smax + r_v


INDEX_FORMAT = 1  # of the structure arrays in a derived map file (shared_index)
_CLS_META = ("cls_lo", "cls_cell", "cls_dims", "cls_off", "cls_count", "lo_all", "hi_all")
_ROWS = ("cell_start", "data", "order", "s_geo_rows")


def shared_index(splat_map: SplatMap, directory: str | Path | None) -> SpatialIndex:
    """The SpatialIndex of `splat_map`, its structure (the large arrays: `data`, `order`,
    `s_geo_rows`, `cell_start`) memory-mapped read-only from a derived file of the map's base in
    the host's map directory (shared.maps.mapfile.derived_path), so that the processes of a host
    (safety, planner) share one copy; the first one builds and writes it (under a lock) and the
    others map it. A map that is not memory-mapped from a base file in `directory`, or no
    directory: an index in memory. The file's arrays are checked against their digest."""
    from shared.maps.mapfile import (
        MapFileError,
        derived_path,
        file_lock,
        mapped_base_digest,
        open_derived,
        write_derived,
    )

    key = mapped_base_digest(splat_map)
    if directory is None or key is None or not (Path(directory) / f"base-{key}.spm").is_file():
        return SpatialIndex(splat_map)
    path = derived_path(directory, key, f"barrier_index_v{INDEX_FORMAT}")

    def load() -> SpatialIndex | None:
        try:
            meta, arrays = open_derived(path, key)
            return SpatialIndex._from_structure(splat_map, meta, arrays)
        except (MapFileError, KeyError, ValueError, TypeError):
            return None

    got = load()
    if got is not None:
        return got
    with file_lock(path.with_name(path.name + ".lock")):
        got = load()
        if got is None:
            built = SpatialIndex(splat_map)
            meta: dict[str, Any] = {k: getattr(built, k).tolist() for k in _CLS_META}
            meta["n_splats"] = built.n_splats
            write_derived(path, key, meta, {k: getattr(built, k) for k in _ROWS})
            del built
            got = load()
        if got is None:
            raise RuntimeError(f"shared_index: {path} was written but cannot be read back")
    return got


_Geometry = tuple[np.ndarray, np.ndarray, np.ndarray]


def _geometry_of(splat_map: SplatMap) -> _Geometry:
    """The arrays the structure depends on (held by reference: a memory-mapped map costs nothing)."""
    return splat_map.means, splat_map.quats, splat_map.log_scales


def _mapped_at(a: np.ndarray) -> tuple[str, int, int] | None:
    """(file, offset, size) of the read-only file map that `a` is a whole view of, or None."""
    b: object = a
    while b is not None:
        if isinstance(b, np.memmap):
            if b.flags.writeable or b.nbytes != a.nbytes:
                return None
            return str(b.filename), int(b.offset), int(b.nbytes)
        b = getattr(b, "base", None)
    return None


def _same_geometry(a: _Geometry, b: _Geometry) -> bool:
    """Bitwise the same arrays: the same object, the same read-only map of an immutable map file
    (the map files are never rewritten in place), or equal contents."""
    def same_map(x: np.ndarray, y: np.ndarray) -> bool:
        mx = _mapped_at(x)
        return mx is not None and mx == _mapped_at(y) and x.shape == y.shape and x.dtype == y.dtype

    return all(x is y or same_map(x, y) or (x.shape == y.shape and x.dtype == y.dtype and np.array_equal(x, y))
               for x, y in zip(a, b, strict=True))


class _Scratch(threading.local):
    def __init__(self) -> None:
        self.idx = np.empty(4096, np.int64)
        self.rho = np.empty(4096, np.float64)
        self.res = np.empty(16, np.float64)


class SafetyBarrier:
    """Fast h_s with a certified truncation error (see the module docstring)."""

    def __init__(self, splat_map: SplatMap | None, eps: float, beta: float, r_v: float, tol: float = 1e-9,
                 index: SpatialIndex | None = None) -> None:
        if index is None and (splat_map is None or len(splat_map) == 0):
            raise ValueError("splat_map: the map has no splats")
        if not (beta > 0 and math.isfinite(beta)):
            raise ValueError(f"beta: expected a positive number, got {beta}")
        if not tol > 0:
            raise ValueError(f"tol: expected a positive tolerance, got {tol}")
        self.eps, self.beta, self.r_v, self.tol = float(eps), float(beta), float(r_v), float(tol)
        self.c = avar_coeff(eps)
        self.index = index if index is not None else SpatialIndex(cast(SplatMap, splat_map))  # not None: checked above
        self.kappa = float(self.index.kappas(self.c, self.r_v).max())  # the largest class's bound
        self._kap_min = float(self.index.kappas(self.c, self.r_v).min())
        self.n_splats = self.index.n_splats
        self._args = self.index.grid_args()
        self._scratch = _Scratch()
        self._hint: tuple[tuple[float, float, float], float] | None = None  # (last p, the cut it needed)

    @classmethod
    def from_index(cls, index: SpatialIndex, eps: float, beta: float, r_v: float, tol: float = 1e-9) -> SafetyBarrier:
        """A barrier over an existing index (parameters change, the map does not)."""
        return cls(None, eps, beta, r_v, tol, index=index)

    def _cold_cut(self, p: np.ndarray) -> float:
        """A first cut level: the exact min rho plus the margin for all N splats."""
        ix = self.index
        rmin = _exact_min(p[0], p[1], p[2], 2.0 * ix.cell - self._kap_min, max(ix.cell, 0.05), self.c, self.r_v,
                          *self._args, ix.lo_all, ix.hi_all, self._kap_min)[0]
        tol_abs = self.tol * max(abs(rmin), H_FLOOR)
        return rmin + (math.log(self.n_splats) - math.log(tol_abs * self.beta)) / self.beta

    def evaluate(self, p: np.ndarray) -> BarrierValue:
        p = np.asarray(p, dtype=np.float64)
        p0, p1, p2 = float(p[0]), float(p[1]), float(p[2])
        hint = self._hint
        dp = math.inf
        if hint is not None:
            q, cut_prev = hint
            dp = math.sqrt((p0 - q[0]) ** 2 + (p1 - q[1]) ** 2 + (p2 - q[2]) ** 2)
        # along a trajectory the last cut (plus the move) is a good first guess; after a
        # jump it would gather far too much, so start from the exact minimum instead
        cut = cut_prev + 2.0 * dp + 1e-4 if dp < HINT_RANGE else self._cold_cut(p)
        sc = self._scratch
        ix = self.index
        while True:
            _barrier_kernel(p0, p1, p2, cut, self.beta, self.c, self.r_v, self.tol, H_FLOOR, self.n_splats,
                            *self._args, ix.lo_all, ix.hi_all, self._kap_min, sc.idx, sc.rho, sc.res)
            r = sc.res
            if r[15] < 0:  # grow the scratch buffers and retry
                need = int(-r[15])
                size = min(max(need + need // 2, 2 * len(sc.idx)), self.n_splats + 1)
                sc.idx = np.empty(size, np.int64)
                sc.rho = np.empty(size, np.float64)
                continue
            if r[15] == 0:  # pragma: no cover
                raise RuntimeError("SafetyBarrier: the cutoff bound did not converge")
            break
        self._hint = ((p0, p1, p2), float(r[13]))
        g = np.array([r[1], r[2], r[3]])
        H = np.array([[r[4], r[5], r[6]], [r[5], r[7], r[8]], [r[6], r[8], r[9]]])
        return BarrierValue(float(r[0]), g, H, float(r[10]), int(r[11]), float(r[12]))

    def h(self, p: np.ndarray) -> float:
        return self.evaluate(p).h

    def warm_up(self) -> float:
        """Compile, or load from numba's cache, every kernel of the per-state path (evaluate,
        h_many, risk_min) at the map's middle, and leave the warm-start hint as it was; the
        seconds it took. A service calls it before it announces: on a fresh checkout (no cache)
        the first call of a kernel compiles for seconds, longer than a stall rule waits (the
        backup row's h_many, first used near a surface, had a fleet's safety service killed)."""
        t0 = time.perf_counter()
        hint = self._hint
        ix = self.index
        p = 0.5 * (np.asarray(ix.lo_all, dtype=np.float64) + np.asarray(ix.hi_all, dtype=np.float64))
        self.evaluate(p)
        self.h_many(np.stack([p, p + 0.01]))
        self.risk_min(p[None, :])
        self._hint = hint
        return time.perf_counter() - t0

    def h_many(self, points: np.ndarray) -> np.ndarray:
        """h_s at each of the points [K, 3] -> [K], in order: equal to [h(p) for p in points] (the
        same cuts, one after the other), in one numba call. The backup row's samples along the
        stopping segment: a per-point Python call cost the tick up to 16 x ~20 us."""
        pts = np.ascontiguousarray(np.atleast_2d(np.asarray(points, dtype=np.float64)))
        out = np.empty(len(pts))
        hint = np.zeros(5)
        if self._hint is not None:
            (hint[0], hint[1], hint[2]), hint[3] = self._hint
            hint[4] = 1.0
        ix, sc = self.index, self._scratch
        done = 0
        while done < len(pts):
            done += _barrier_h_many(pts[done:], out[done:], hint, HINT_RANGE, 2.0 * ix.cell - self._kap_min,
                                    max(ix.cell, 0.05), math.log(self.n_splats), self.beta, self.c, self.r_v,
                                    self.tol, H_FLOOR, self.n_splats, *self._args, ix.lo_all, ix.hi_all,
                                    self._kap_min, sc.idx, sc.rho, sc.res)
            if done < len(pts):
                if sc.res[15] == 0:  # pragma: no cover
                    raise RuntimeError("SafetyBarrier: the cutoff bound did not converge")
                need = int(-sc.res[15])  # grow the scratch buffers and go on from the point that needed it
                size = min(max(need + need // 2, 2 * len(sc.idx)), self.n_splats + 1)
                sc.idx = np.empty(size, np.int64)
                sc.rho = np.empty(size, np.float64)
        if hint[4] > 0.0:
            self._hint = ((float(hint[0]), float(hint[1]), float(hint[2])), float(hint[3]))
        return out

    def risk_min(self, points: np.ndarray) -> np.ndarray:
        """Exact min_i rho_i per point [K, 3] -> [K] (r_min of the paper's risk mask); one
        numba call for all points."""
        pts = np.ascontiguousarray(np.atleast_2d(np.asarray(points, dtype=np.float64)))
        out = np.empty(len(pts))
        ix = self.index
        _risk_min_batch(pts, out, 2.0 * ix.cell - self._kap_min, max(ix.cell, 0.05), self.c, self.r_v,
                        *self._args, ix.lo_all, ix.hi_all, self._kap_min)
        return out
