"""The numba kernels of shared.planning.lazyfield: a block's bound and sums, one voxel's sum, the
reads of A* and of its clearance penalty, the drops of an update.

F, the field's arrays: h, done, lo, dims, bsz, d, var, s_geo, cls_lo, cls_cell, cls_dims, cls_off,
cell_start, Rk, buf, cnt, sat, bix. P, its scalars: res, c, r_v, beta, h_cut, h_free, w_clear,
d_pref, S_stop, the offsets' reach (voxels). Block states (done): 0 not read, 1 free by its bound
(its voxels hold the bound), 2 exact, 3 decided (exact but at the voxels flagged in sat, which hold
an upper bound < h_free).

Decided blocks: the voxel sums S (terms exp(-beta (rho_i - h_cut)) > 0, added in row order) only
grow, and h = h_cut - log1p(S) / beta falls with S; once a partial sum passes
S_stop = expm1(beta (h_cut - h_free)) (1 + 1e-6) + 1e-6 the voxel's h is below h_free by at least
~1e-6 / beta (far beyond the float rounding of h), so the voxel is blocked whatever the remaining
rows add: they are skipped and the voxel holds h of its partial sum, an upper bound of the build's
value that is still < h_free. A* and the penalty read only free / blocked; a value is made exact
(the voxel's whole sum, `_exact_voxel`) where a sample needs it.
"""

from __future__ import annotations

import heapq
import math

import numba
import numpy as np

from shared.osutil import clear_stale_numba_cache
from shared.planning.grid import _add_row, _rows_near, _splat_box, _voxel_rho
from shared.planning.search import _walk_back

# numba's cache does not see edits of the modules compiled in here
clear_stale_numba_cache(__file__, ("shared.planning.grid", "shared.planning.search", "shared.safety.barrier_rows",
                                   "shared.safety.cell_kernels", "shared.safety.risk"))


@numba.njit(cache=True, nogil=True)
def _eval_block(h, sat, lo, res, dims, b0, b1, b2, bsz, d, var, s_geo, c, r_v, beta, h_cut,  # type: ignore[no-untyped-def]
                cls_lo, cls_cell, cls_dims, cls_off, cell_start, Rk, buf, h_free, S_stop, exact):
    """Block (b0, b1, b2): unless `exact`, first a lower bound of h over it (every row's rho at
    least its distance to the block less the block's half-diagonal, less c sqrt(s^2 + var) + r_v:
    each term of the build's sum at most exp(-beta (that - h_cut))); when it is >= h_free the
    block is free, its voxels hold the bound, and 1 is returned. Else the build's sum, voxel by
    voxel, over the rows near it in row order: all of it (`exact`: 2), or each voxel's until it
    passes S_stop (3 when some voxel stopped early: those are flagged in sat, else 2)."""
    a0, q0, k0 = b0 * bsz[0], b1 * bsz[1], b2 * bsz[2]
    a1, q1, k1 = min(a0 + bsz[0], dims[0]) - 1, min(q0 + bsz[1], dims[1]) - 1, min(k0 + bsz[2], dims[2]) - 1
    blo = np.array([lo[0] + a0 * res, lo[1] + q0 * res, lo[2] + k0 * res])
    bhi = np.array([lo[0] + a1 * res, lo[1] + q1 * res, lo[2] + k1 * res])
    n = _rows_near(blo, bhi, Rk, cls_lo, cls_cell, cls_dims, cls_off, cell_start, buf)
    sat[a0:a1 + 1, q0:q1 + 1, k0:k1 + 1] = False
    if not exact:
        xc = 0.5 * (blo + bhi)
        hd = 0.5 * math.sqrt(((bhi - blo) ** 2).sum())
        S_up = 0.0
        for t in range(n):
            i = buf[t]
            dd = math.sqrt((d[i, 0] - xc[0]) ** 2 + (d[i, 1] - xc[1]) ** 2 + (d[i, 2] - xc[2]) ** 2)
            rho_lb = dd - hd - c * math.sqrt(s_geo[i] * s_geo[i] + var[i]) - r_v
            if rho_lb < h_cut:
                S_up += math.exp(-beta * (rho_lb - h_cut))
                if S_up > S_stop:  # the bound is below h_free already (S_stop's margin): the sums decide
                    break
        h_lb = h_cut - math.log1p(S_up) / beta - 1e-9  # (1e-9: the rounding of the exact sums)
        if S_up <= S_stop and h_lb >= h_free:
            h[a0:a1 + 1, q0:q1 + 1, k0:k1 + 1] = h_lb
            return 1
    stop = math.inf if exact else S_stop
    rows = buf[:n]  # (ascending already: _rows_near walks classes, then cells, in row order)
    S = np.zeros((a1 - a0 + 1, q1 - q0 + 1, k1 - k0 + 1))
    cut = np.zeros(S.shape, np.bool_)
    no_mask = np.zeros((0, 0, 0), np.bool_)
    for t in range(n):
        i = rows[t]
        R = c * math.sqrt(s_geo[i] * s_geo[i] + var[i]) + r_v + h_cut
        R2 = R * R
        # a row whose ball misses the box of the block's voxel centres adds nothing (with a
        # margin far above the rounding of the voxel tests below)
        e0 = max(blo[0] - d[i, 0], 0.0, d[i, 0] - bhi[0])
        e1 = max(blo[1] - d[i, 1], 0.0, d[i, 1] - bhi[1])
        e2 = max(blo[2] - d[i, 2], 0.0, d[i, 2] - bhi[2])
        if e0 * e0 + e1 * e1 + e2 * e2 > R2 * (1.0 + 1e-9) + 1e-12:
            continue
        i0, i1, j0, j1, l0, l1 = _splat_box(d[i, 0], d[i, 1], d[i, 2], R, lo, res, dims)
        i0, i1, j0, j1, l0, l1 = max(i0, a0), min(i1, a1), max(j0, q0), min(j1, q1), max(l0, k0), min(l1, k1)
        _add_row(S, a0, q0, k0, cut, stop, no_mask, d, var, i, R2, i0, i1, j0, j1, l0, l1, lo, res, c, r_v, beta,
                 h_cut)
    some = False
    for a in range(a0, a1 + 1):
        for b in range(q0, q1 + 1):
            for k in range(k0, k1 + 1):
                h[a, b, k] = h_cut - math.log1p(S[a - a0, b - q0, k - k0]) / beta
                if cut[a - a0, b - q0, k - k0]:
                    sat[a, b, k] = True
                    some = True
                    if h[a, b, k] >= h_free:  # (cannot happen, S_stop's margin; never report it free)
                        h[a, b, k] = -math.inf
    return 3 if some else 2


@numba.njit(cache=True, nogil=True)
def _exact_voxel(F, P, a, b, k):  # type: ignore[no-untyped-def]
    """The build's h at voxel (a, b, k): its whole sum, the terms of the rows near it in row order
    (the block kernel's arithmetic, term for term); its sat flag cleared."""
    h, done, lo, dims, bsz, d, var, s_geo, cls_lo, cls_cell, cls_dims, cls_off, cell_start, Rk, buf, cnt, sat, bix = F
    res, c, r_v, beta, h_cut = P[0], P[1], P[2], P[3], P[4]
    x = np.array([lo[0] + a * res, lo[1] + b * res, lo[2] + k * res])
    n = _rows_near(x, x, Rk, cls_lo, cls_cell, cls_dims, cls_off, cell_start, buf)
    m = 0  # the rows whose ball holds the voxel (the block kernel's tests), to buf[:m]
    for t in range(n):
        i = buf[t]
        R = c * math.sqrt(s_geo[i] * s_geo[i] + var[i]) + r_v + h_cut
        R2 = R * R
        w0 = d[i, 0] - (lo[0] + a * res)
        w1 = d[i, 1] - (lo[1] + b * res)
        d01 = w0 * w0 + w1 * w1
        if d01 > R2:
            continue
        w2 = d[i, 2] - (lo[2] + k * res)
        if d01 + w2 * w2 > R2:
            continue
        i0, i1, j0, j1, l0, l1 = _splat_box(d[i, 0], d[i, 1], d[i, 2], R, lo, res, dims)
        if a < i0 or a > i1 or b < j0 or b > j1 or k < l0 or k > l1:
            continue
        buf[m] = i
        m += 1
    rows = buf[:m]  # (only these, still ascending: their terms are added in row order)
    S = 0.0
    for t in range(m):
        i = rows[t]
        w0 = d[i, 0] - (lo[0] + a * res)
        w1 = d[i, 1] - (lo[1] + b * res)
        d01 = w0 * w0 + w1 * w1
        w2 = d[i, 2] - (lo[2] + k * res)
        rho = _voxel_rho(d, var, i, w0, w1, w2, d01 + w2 * w2, c, r_v)
        if rho < h_cut:
            S += math.exp(-beta * (rho - h_cut))
    h[a, b, k] = h_cut - math.log1p(S) / beta
    sat[a, b, k] = False
    cnt[1] += 1


@numba.njit(cache=True, nogil=True)
def _read_block(F, P, b0, b1, b2, exact):  # type: ignore[no-untyped-def]
    """Evaluate block (b0, b1, b2) if it is not yet (`exact`: unless it is exact already)."""
    h, done, lo, dims, bsz, d, var, s_geo, cls_lo, cls_cell, cls_dims, cls_off, cell_start, Rk, buf, cnt, sat, bix = F
    st = done[b0, b1, b2]
    if st == 0 or (exact and st != 2):
        done[b0, b1, b2] = _eval_block(h, sat, lo, P[0], dims, b0, b1, b2, bsz, d, var, s_geo, P[1], P[2], P[3],
                                       P[4], cls_lo, cls_cell, cls_dims, cls_off, cell_start, Rk, buf, P[5], P[8],
                                       exact)
        cnt[0] += 1


@numba.njit(cache=True, nogil=True)
def _ensure_box(F, P, i0, i1, j0, j1, k0, k1, exact):  # type: ignore[no-untyped-def]
    bix = F[17]
    for b0 in range(bix[0, i0], bix[0, i1] + 1):
        for b1 in range(bix[1, j0], bix[1, j1] + 1):
            for b2 in range(bix[2, k0], bix[2, k1] + 1):
                _read_block(F, P, b0, b1, b2, exact)


@numba.njit(cache=True, nogil=True)
def _ensure_cells(F, P, f, exact):  # type: ignore[no-untyped-def]
    """The in-grid corners of the cells f [K, 3] (floor of voxel coordinates) read (`exact`: their
    build's values); returns, per cell, whether a corner holds a bound below h_free (sat)."""
    done, dims, sat, bix = F[1], F[3], F[16], F[17]
    out = np.zeros(f.shape[0], np.bool_)
    for t in range(f.shape[0]):
        for x in range(f[t, 0], f[t, 0] + 2):
            if x < 0 or x >= dims[0]:
                continue
            for y in range(f[t, 1], f[t, 1] + 2):
                if y < 0 or y >= dims[1]:
                    continue
                for z in range(f[t, 2], f[t, 2] + 2):
                    if 0 <= z < dims[2]:
                        st = done[bix[0, x], bix[1, y], bix[2, z]]
                        if st == 0 or (exact and st == 1):
                            _read_block(F, P, bix[0, x], bix[1, y], bix[2, z], exact)
                        elif exact and st == 3 and sat[x, y, z]:
                            _exact_voxel(F, P, x, y, z)
                        if sat[x, y, z]:
                            out[t] = True
    return out


@numba.njit(cache=True, nogil=True, inline="always")
def _free_known(h, done, bix, blocked, h_free, a, b, k):  # type: ignore[no-untyped-def]
    """1 when voxel (a, b, k) is free (h >= h_free and not blocked), 0 when not, -1 when its block
    is unread. (The hot loops take F's arrays, never F: numba copies a tuple argument of an
    inlined function item by item, a reference count each, which costs more than the read.)"""
    if blocked[a, b, k]:
        return 0
    if done[bix[0, a], bix[1, b], bix[2, k]] == 0:
        return -1
    return 1 if h[a, b, k] >= h_free else 0


@numba.njit(cache=True, nogil=True, inline="always")
def _penalty_scan(h, done, bix, dims, blocked, pen, pen_done, offs, dist, P, a, b, k):  # type: ignore[no-untyped-def]
    """w (1 - d / d_pref) clipped to [0, w], d the distance to the nearest blocked voxel (cached);
    -1 - (the flat index of an unread block it needs) when it meets one: read it, then ask again."""
    if pen_done[a, b, k]:
        return pen[a, b, k]
    h_free, w, pref = P[5], P[6], P[7]
    v = 0.0
    r = int(P[9])  # the offsets' reach: farther from the grid's faces, no bounds checks
    inside = a >= r and b >= r and k >= r and a + r < dims[0] and b + r < dims[1] and k + r < dims[2]
    for t in range(offs.shape[0]):
        x, y, z = a + offs[t, 0], b + offs[t, 1], k + offs[t, 2]
        if not inside and (x < 0 or y < 0 or z < 0 or x >= dims[0] or y >= dims[1] or z >= dims[2]):
            continue
        fr = _free_known(h, done, bix, blocked, h_free, x, y, z)
        if fr < 0:
            return -1.0 - ((bix[0, x] * done.shape[1] + bix[1, y]) * done.shape[2] + bix[2, z])
        if fr == 0:
            v = w * min(max(1.0 - dist[t] / pref, 0.0), 1.0)
            break
    pen[a, b, k] = v
    pen_done[a, b, k] = True
    return v


@numba.njit(cache=True, nogil=True)
def _astar_lazy(F, P, blocked, pen, pen_done, offs, dist, start, goal, max_expand, h_weight):  # type: ignore[no-untyped-def]
    """shared.planning.search._astar with free and penalty read from the lazy field (the same
    heap and the same order: the same path on the same values)."""
    h, done, dims, bix = F[0], F[1], F[3], F[17]
    res, h_free = P[0], P[5]
    nx, ny, nz = dims[0], dims[1], dims[2]
    n = nx * ny * nz
    g = np.zeros(n)  # (zeros and a flag: untouched pages stay unmapped on a big grid)
    seen = np.zeros(n, dtype=np.bool_)
    parent = np.zeros(n, dtype=np.int64)
    closed = np.zeros(n, dtype=np.bool_)
    s = (start[0] * ny + start[1]) * nz + start[2]
    t = (goal[0] * ny + goal[1]) * nz + goal[2]
    g[s] = 0.0
    seen[s] = True
    parent[s] = -1
    heap = [(0.0, s)]
    expanded = 0
    gx, gy, gz = goal[0], goal[1], goal[2]
    while len(heap) > 0:
        f, v = heapq.heappop(heap)
        if closed[v]:
            continue
        closed[v] = True
        expanded += 1
        if v == t or expanded > max_expand:
            break
        k = v % nz
        j = (v // nz) % ny
        i = v // (ny * nz)
        pv = _penalty_scan(h, done, bix, dims, blocked, pen, pen_done, offs, dist, P, i, j, k)
        while pv < 0.0:  # a block to read first (here: F is passed in this body only)
            q = int(-1.0 - pv)
            _read_block(F, P, q // (done.shape[1] * done.shape[2]), (q // done.shape[2]) % done.shape[1],
                        q % done.shape[2], False)
            pv = _penalty_scan(h, done, bix, dims, blocked, pen, pen_done, offs, dist, P, i, j, k)
        for di in range(-1, 2):
            a = i + di
            if a < 0 or a >= nx:
                continue
            for dj in range(-1, 2):
                b = j + dj
                if b < 0 or b >= ny:
                    continue
                for dk in range(-1, 2):
                    if di == 0 and dj == 0 and dk == 0:
                        continue
                    c = k + dk
                    if c < 0 or c >= nz:
                        continue
                    fr = _free_known(h, done, bix, blocked, h_free, a, b, c)
                    if fr < 0:
                        _read_block(F, P, bix[0, a], bix[1, b], bix[2, c], False)
                        fr = _free_known(h, done, bix, blocked, h_free, a, b, c)
                    if fr == 0:
                        continue
                    w = (a * ny + b) * nz + c
                    if closed[w]:
                        continue
                    step = res * math.sqrt(di * di + dj * dj + dk * dk)
                    pw = _penalty_scan(h, done, bix, dims, blocked, pen, pen_done, offs, dist, P, a, b, c)
                    while pw < 0.0:
                        q = int(-1.0 - pw)
                        _read_block(F, P, q // (done.shape[1] * done.shape[2]), (q // done.shape[2]) % done.shape[1],
                                    q % done.shape[2], False)
                        pw = _penalty_scan(h, done, bix, dims, blocked, pen, pen_done, offs, dist, P, a, b, c)
                    cost = g[v] + step * (1.0 + 0.5 * (pv + pw))
                    if not seen[w] or cost < g[w]:
                        g[w] = cost
                        seen[w] = True
                        parent[w] = v
                        hh = res * math.sqrt((a - gx) ** 2 + (b - gy) ** 2 + (c - gz) ** 2)
                        heapq.heappush(heap, (cost + h_weight * hh, w))
    if not closed[t]:
        return np.empty((0, 3), dtype=np.int64), expanded
    return _walk_back(parent, t, ny, nz), expanded


@numba.njit(cache=True, nogil=True)
def _drop_blocks(done, pen_done, lo, res, dims, bsz, d, rows, R, halo):  # type: ignore[no-untyped-def]
    """Mark unevaluated every block that row rows[t] (ball radius R[t] about its mean) can reach,
    and the penalties within `halo` voxels of them; returns the number of blocks dropped.

    A row reaches a block when its mean is within R + hd of the block's centre xc (hd the
    half-diagonal of the block's voxel centres, as _eval_block takes them): its bound's term is
    there exactly then (rho_lb < h_cut), and a voxel centre within R of the mean is within hd of
    xc. Every other block holds the same values, bound or exact, before and after."""
    n = 0
    hd_full = 0.5 * res * math.sqrt(float((bsz[0] - 1) ** 2 + (bsz[1] - 1) ** 2 + (bsz[2] - 1) ** 2))
    for t in range(rows.shape[0]):
        i = rows[t]
        reach = R[t] + hd_full
        i0, i1, j0, j1, k0, k1 = _splat_box(d[i, 0], d[i, 1], d[i, 2], reach, lo, res, dims)
        if i0 > i1 or j0 > j1 or k0 > k1:
            continue
        for b0 in range(i0 // bsz[0], i1 // bsz[0] + 1):
            a0, a1 = b0 * bsz[0], min((b0 + 1) * bsz[0], dims[0]) - 1
            for b1 in range(j0 // bsz[1], j1 // bsz[1] + 1):
                q0, q1 = b1 * bsz[1], min((b1 + 1) * bsz[1], dims[1]) - 1
                for b2 in range(k0 // bsz[2], k1 // bsz[2] + 1):
                    if done[b0, b1, b2] == 0:
                        continue
                    l0, l1 = b2 * bsz[2], min((b2 + 1) * bsz[2], dims[2]) - 1
                    # the block's voxel centres' box (its centre, its half-diagonal), as _eval_block's
                    x0, x1 = lo[0] + a0 * res, lo[0] + a1 * res
                    y0, y1 = lo[1] + q0 * res, lo[1] + q1 * res
                    z0, z1 = lo[2] + l0 * res, lo[2] + l1 * res
                    hd = 0.5 * math.sqrt((x1 - x0) ** 2 + (y1 - y0) ** 2 + (z1 - z0) ** 2)
                    dd = math.sqrt((d[i, 0] - 0.5 * (x0 + x1)) ** 2 + (d[i, 1] - 0.5 * (y0 + y1)) ** 2
                                   + (d[i, 2] - 0.5 * (z0 + z1)) ** 2)
                    if dd > (R[t] + hd) * (1.0 + 1e-9) + 1e-9:  # (a margin far above the rounding)
                        continue
                    done[b0, b1, b2] = 0
                    n += 1
                    for a in range(max(a0 - halo, 0), min(a1 + 1 + halo, dims[0])):
                        for b in range(max(q0 - halo, 0), min(q1 + 1 + halo, dims[1])):
                            for k in range(max(l0 - halo, 0), min(l1 + 1 + halo, dims[2])):
                                pen_done[a, b, k] = False
    return n
