"""The build of shared.safety.spatial_index.SpatialIndex in three numba passes over the splats.

1. `_largest_log_scale`: max_j log s_ij per splat (float32, exact; the caller takes np.exp in
   float64 as the numpy build did, so s_geo and every kappa_k are the same numbers);
2. `_class_bounds`: per size class the box of its means, its count and its largest s_geo;
3. `_cell_keys` + `_scatter_rows`: the key off_k + cell of every splat, then a counting sort
   on it (a count per cell, its prefix sum, a stable scatter in map order): the row order is
   argsort(key, stable) without the sort, and each splat's row of `data` (mu, the upper
   triangle of Sigma = R S^2 R^T) is written as the splat is read, in map order.

The cell of a splat, ijk = clip(int((mu - lo_k) / h_k), 0, d_k - 1), is the same float64
arithmetic as the numpy build's, so the structure (classes, order, cell_start) is the same array
for array; Sigma's entries are plain float64 sums of three products (numpy's batched matmul
rounds some of them differently: within an ulp of the larger terms,
tests/safety/test_spatial_index_build.py). `_variance_rows` is the variance part (pos_var per row,
each class's largest sqrt(s_geo^2 + pos_var)) in one pass, for the build and for pos_var updates.
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True)
def _largest_log_scale(log_scales: np.ndarray,  # [N, 3] float32
                       out: np.ndarray,  # [N] float64, written
                       ) -> None:
    for i in range(log_scales.shape[0]):
        m = log_scales[i, 0]
        for j in range(1, 3):
            v = log_scales[i, j]
            if v > m or v != v:  # (NaN propagates, as numpy's max)
                m = v
        out[i] = np.float64(m)


@numba.njit(cache=True)
def _class_bounds(means: np.ndarray,  # [N, 3]
                  cls: np.ndarray,  # [N] int64, 0 .. K-1
                  s_geo: np.ndarray,  # [N]
                  n_cls: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(lo [K, 3], hi [K, 3], count [K], largest s_geo [K]) of the means of each class."""
    lo = np.full((n_cls, 3), np.inf)
    hi = np.full((n_cls, 3), -np.inf)
    count = np.zeros(n_cls, np.int64)
    smax = np.zeros(n_cls)
    for i in range(means.shape[0]):
        k = cls[i]
        count[k] += 1
        if s_geo[i] > smax[k]:
            smax[k] = s_geo[i]
        for a in range(3):
            v = np.float64(means[i, a])
            if v < lo[k, a]:
                lo[k, a] = v
            if v > hi[k, a]:
                hi[k, a] = v
    return lo, hi, count, smax


@numba.njit(cache=True)
def _cell_keys(means: np.ndarray,  # [N, 3]
               cls: np.ndarray,  # [N] int64
               lo: np.ndarray,  # [K, 3] the classes' boxes' low corners (unshifted)
               h: np.ndarray,  # [K] the classes' cells [m]
               dims: np.ndarray,  # [K, 3] int64
               base: np.ndarray,  # [K] int64: the first key of each class
               n_keys: int) -> tuple[np.ndarray, np.ndarray]:
    """(key [N], count per key [n_keys]): key = base_k + the flat cell of the splat in class k."""
    n = means.shape[0]
    key = np.empty(n, np.int64)
    count = np.zeros(n_keys, np.int64)
    for i in range(n):
        k = cls[i]
        flat = 0
        for a in range(3):
            c = np.int64((np.float64(means[i, a]) - lo[k, a]) / h[k])  # truncation, as astype(int64)
            c = min(max(c, 0), dims[k, a] - 1)
            flat = flat * dims[k, a] + c
        key[i] = base[k] + flat
        count[key[i]] += 1
    return key, count


@numba.njit(cache=True)
def _scatter_rows(key: np.ndarray,  # [N] int64
                  first: np.ndarray,  # [n_keys] int64: the first row of each key (the exclusive prefix sum)
                  means: np.ndarray,  # [N, 3]
                  quats: np.ndarray,  # [N, 4] (w, x, y, z), not necessarily unit
                  log_scales: np.ndarray,  # [N, 3]
                  s_geo: np.ndarray,  # [N]
                  order: np.ndarray,  # [N] int64, written
                  data: np.ndarray,  # [N, 9] float64, written
                  s_rows: np.ndarray,  # [N] float64, written
                  ) -> None:
    """Splat i goes to row first[key_i]++ (stable): order[row] = i, data[row] = (mu_i, cov6_i),
    s_rows[row] = s_geo_i. (The caller allocates: numpy arrays, no numba-owned memory.)"""
    nxt = first.copy()
    for i in range(key.shape[0]):
        r = nxt[key[i]]
        nxt[key[i]] = r + 1
        order[r] = i
        s_rows[r] = s_geo[i]
        for a in range(3):
            data[r, a] = means[i, a]
        w = np.float64(quats[i, 0])
        x = np.float64(quats[i, 1])
        y = np.float64(quats[i, 2])
        z = np.float64(quats[i, 3])
        nq = math.sqrt(w * w + x * x + y * y + z * z)
        w, x, y, z = w / nq, x / nq, y / nq, z / nq
        s0 = math.exp(np.float64(log_scales[i, 0]))
        s1 = math.exp(np.float64(log_scales[i, 1]))
        s2 = math.exp(np.float64(log_scales[i, 2]))
        # the columns of R scaled: (R S)_ab = R_ab s_b
        a00, a01, a02 = (1 - 2 * (y * y + z * z)) * s0, 2 * (x * y - w * z) * s1, 2 * (x * z + w * y) * s2
        a10, a11, a12 = 2 * (x * y + w * z) * s0, (1 - 2 * (x * x + z * z)) * s1, 2 * (y * z - w * x) * s2
        a20, a21, a22 = 2 * (x * z - w * y) * s0, 2 * (y * z + w * x) * s1, (1 - 2 * (x * x + y * y)) * s2
        data[r, 3] = a00 * a00 + a01 * a01 + a02 * a02
        data[r, 4] = a00 * a10 + a01 * a11 + a02 * a12
        data[r, 5] = a00 * a20 + a01 * a21 + a02 * a22
        data[r, 6] = a10 * a10 + a11 * a11 + a12 * a12
        data[r, 7] = a10 * a20 + a11 * a21 + a12 * a22
        data[r, 8] = a20 * a20 + a21 * a21 + a22 * a22


@numba.njit(cache=True)
def _csr_starts(first: np.ndarray,  # [n_keys + 1] int64: the exclusive prefix sum, total last
                base: np.ndarray,  # [K] int64
                n_cells: np.ndarray,  # [K] int64: prod(dims_k)
                out: np.ndarray,  # [n_keys + K] int64, written
                ) -> None:
    """cell_start: class k's prod(d_k) + 1 entries from off_k = base_k + k (its cells' first
    rows, then the row after its last)."""
    for k in range(base.shape[0]):
        for c in range(n_cells[k] + 1):
            out[base[k] + k + c] = first[base[k] + c]


@numba.njit(cache=True, nogil=True)
def _variance_rows(order: np.ndarray,  # [N] int64: data row r is splat order[r]
                   pos_var: np.ndarray,  # [N] (map order; float32 or float64)
                   s_geo_rows: np.ndarray,  # [N]
                   cls_count: np.ndarray,  # [K] int64: the rows of each class, in row order
                   var: np.ndarray,  # [N] float64, written: pos_var per row
                   cls_smax: np.ndarray,  # [K] float64, written: max over the class of sqrt(s_geo^2 + var)
                   ) -> tuple[float, int]:
    """The variance part of the index in one pass; returns (the smallest var, the first splat
    whose pos_var is not finite and >= 0, or -1)."""
    r = 0
    v_min = math.inf
    bad = -1
    for k in range(cls_count.shape[0]):
        m = -math.inf
        for _ in range(cls_count[k]):
            v = np.float64(pos_var[order[r]])
            if not (0.0 <= v < math.inf) and (bad < 0 or order[r] < bad):
                bad = order[r]
            var[r] = v
            v_min = min(v_min, v)
            m = max(m, math.sqrt(s_geo_rows[r] * s_geo_rows[r] + v))
            r += 1
        cls_smax[k] = m
    return v_min, bad
