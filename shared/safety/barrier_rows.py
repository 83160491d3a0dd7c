"""The per-row closed forms and the exact minimum of the certified fast barrier
(shared.safety.barrier.SafetyBarrier); the certified log-sum-exp is in
shared.safety.barrier_kernels.

They read the grid arguments of a shared.safety.spatial_index.SpatialIndex (`grid_args()`:
cls_lo, cls_cell, cls_dims, cls_off, cls_smax, cell_start, data, var). A splat's row of `data`
[N, 9] is mu (3), cov6 (6: xx xy xz yy yz zz); its position variance is var[row].

- `_rho_row`: rho_i(p) for one row (at a centre, b < CENTRE_B2, shared.safety.risk's lower
  value); `_derivs_terms`: its gradient and Hessian, closed form (the
  scalar form of shared.safety.risk.splat_risk, which the brute force
  shared.safety.barrier.BruteForceBarrier uses over every splat); `_derivs_sums`: their weighted
  sums over many rows, vectorised;
- `_min_scan`, `_exact_min`, `_risk_min_batch`: the exact min_i rho_i.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from shared.osutil import clear_stale_numba_cache
from shared.safety.cell_kernels import _cell_box
from shared.safety.risk import CENTRE_B2

# numba's cache does not see edits of the modules compiled in here
clear_stale_numba_cache(__file__, ("shared.safety.cell_kernels", "shared.safety.risk"))


@numba.njit(cache=True, fastmath=False, inline="always")
def _centre_rho(d: np.ndarray, v: np.ndarray, k: int, c: float, r_v: float) -> float:  # [N, 9], [N]
    """rho of row k at its own centre (|mu - p|^2 < CENTRE_B2): the axis directions' infimum,
    -c sqrt(max_j Sigma_jj + var) - r_v (shared.safety.risk's convention), >= -kappa_k."""
    rc: float = -c * math.sqrt(max(d[k, 3], d[k, 6], d[k, 8]) + v[k]) - r_v
    return rc


@numba.njit(cache=True, fastmath=False, inline="always")
def _rho_row(p0: float, p1: float, p2: float, d: np.ndarray, v: np.ndarray, k: int, c: float,  # [N, 9], [N]
             r_v: float) -> float:
    w0 = d[k, 0] - p0
    w1 = d[k, 1] - p1
    w2 = d[k, 2] - p2
    b = w0 * w0 + w1 * w1 + w2 * w2
    if b < CENTRE_B2:
        return _centre_rho(d, v, k, c, r_v)
    a = (d[k, 3] * w0 * w0 + d[k, 6] * w1 * w1 + d[k, 8] * w2 * w2
         + 2.0 * (d[k, 4] * w0 * w1 + d[k, 5] * w0 * w2 + d[k, 7] * w1 * w2))
    r: float = math.sqrt(b) - c * math.sqrt(a / b + v[k]) - r_v
    return r


@numba.njit(cache=True, inline="always")
def _derivs_terms(w0: float, w1: float, w2: float, s00: float, s01: float, s02: float, s11: float, s12: float,
                  s22: float, v: float, c: float
                  ) -> tuple[float, float, float, float, float, float, float, float, float]:
    """grad rho (3) and the upper triangle of hess rho (6: 00 01 02 11 12 22) of a splat at
    w = mu - p with covariance (s00 .. s22) and position variance v, closed form (see
    shared.safety.risk), as scalars. Two divisions and two square roots: 1/m = 1/sqrt(b) gives
    1/b = (1/m)^2, and hc = 1/(2 s) gives c / (4 s^3) = 2 c hc^3."""
    im = 1.0 / math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    ib = im * im
    sw0 = s00 * w0 + s01 * w1 + s02 * w2
    sw1 = s01 * w0 + s11 * w1 + s12 * w2
    sw2 = s02 * w0 + s12 * w1 + s22 * w2
    q = (w0 * sw0 + w1 * sw1 + w2 * sw2) * ib
    s2 = q + v
    hc = 0.5 / math.sqrt(s2)
    gq0 = 2.0 * (sw0 - q * w0) * ib
    gq1 = 2.0 * (sw1 - q * w1) * ib
    gq2 = 2.0 * (sw2 - q * w2) * ib
    ch = c * hc
    g0 = -(w0 * im - ch * gq0)
    g1 = -(w1 * im - ch * gq1)
    g2 = -(w2 * im - ch * gq2)
    cf = 2.0 * ch * hc * hc  # c / (4 s^3)
    u0, u1, u2 = w0 * im, w1 * im, w2 * im
    k2 = 2.0 * ib * ch  # c hq / (2 s) = k2 ((S - q I) - (w gq^T + gq w^T))

    # hess rho = (I - u u^T) / m - c (hq / (2 s) - gq gq^T / (4 s^3))
    h00 = (1.0 - u0 * u0) * im - k2 * ((s00 - q) - 2.0 * w0 * gq0) + cf * gq0 * gq0
    h01 = (-u0 * u1) * im - k2 * (s01 - (w0 * gq1 + gq0 * w1)) + cf * gq0 * gq1
    h02 = (-u0 * u2) * im - k2 * (s02 - (w0 * gq2 + gq0 * w2)) + cf * gq0 * gq2
    h11 = (1.0 - u1 * u1) * im - k2 * ((s11 - q) - 2.0 * w1 * gq1) + cf * gq1 * gq1
    h12 = (-u1 * u2) * im - k2 * (s12 - (w1 * gq2 + gq1 * w2)) + cf * gq1 * gq2
    h22 = (1.0 - u2 * u2) * im - k2 * ((s22 - q) - 2.0 * w2 * gq2) + cf * gq2 * gq2
    return g0, g1, g2, h00, h01, h02, h11, h12, h22


# fastmath: only reassociation and contraction (the sums vectorise: 4 terms at once, the rows' loads
# gathered into vectors), and numpy's error model (a Python-style division check blocks the vectoriser).
# The derivative sums are not part of h's certificate; their rounding stays ~1e-16 relative (tested
# against the brute force). A row here is never at a centre (b < CENTRE_B2): _barrier_kernel leaves those out.
@numba.njit(cache=True, fastmath={"reassoc", "contract"}, error_model="numpy")
def _derivs_sums(c: float, rows: np.ndarray, e: np.ndarray, data: np.ndarray, var: np.ndarray,  # [n] x 2, [N, 9], [N]
                 p0: float, p1: float, p2: float
                 ) -> tuple[float, float, float, float, float, float, float, float, float, float, float, float,
                            float, float, float]:
    """sum_t e_t grad rho_t (3), sum_t e_t hess rho_t (6, upper) and sum_t e_t grad rho_t grad rho_t^T
    (6, upper) over the rows[t] of data (mu, cov6) and var, with weights e[t]."""
    G0 = G1 = G2 = 0.0
    A00 = A01 = A02 = A11 = A12 = A22 = 0.0
    B00 = B01 = B02 = B11 = B12 = B22 = 0.0
    for t in range(e.shape[0]):
        j = rows[t]
        et = e[t]
        g0, g1, g2, h00, h01, h02, h11, h12, h22 = _derivs_terms(data[j, 0] - p0, data[j, 1] - p1, data[j, 2] - p2,
                                                                 data[j, 3], data[j, 4], data[j, 5], data[j, 6],
                                                                 data[j, 7], data[j, 8], var[j], c)
        G0 += et * g0
        G1 += et * g1
        G2 += et * g2
        A00 += et * h00
        A01 += et * h01
        A02 += et * h02
        A11 += et * h11
        A12 += et * h12
        A22 += et * h22
        B00 += et * g0 * g0
        B01 += et * g0 * g1
        B02 += et * g0 * g2
        B11 += et * g1 * g1
        B12 += et * g1 * g2
        B22 += et * g2 * g2
    return G0, G1, G2, A00, A01, A02, A11, A12, A22, B00, B01, B02, B11, B12, B22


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
        d1, d2 = cls_dims[k, 1], cls_dims[k, 2]
        ix0, ix1, iy0, iy1, iz0, iz1 = _cell_box(p0, p0, p1, p1, p2, p2, R, cls_lo[k, 0], cls_lo[k, 1], cls_lo[k, 2],
                                                 cls_cell[k], cls_dims[k, 0], d1, d2)
        kap = c * cls_smax[k] + r_v
        for ix in range(ix0, ix1 + 1):
            for iy in range(iy0, iy1 + 1):
                base = cls_off[k] + (ix * d1 + iy) * d2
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
