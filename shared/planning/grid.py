"""The AV@R risk field on a voxel grid, for planning.

Each voxel centre x gets the soft-min the filter protects,

    h(x) = -(1/beta) log sum_i exp(-beta rho_i(x)),   rho_i = |mu_i - x| - c_eps s_i(x) - r_v

(shared.safety.risk), accumulated splat by splat: splat i adds exp(-beta rho_i(x)) to every
voxel within R_i = c_eps s_max,i + r_v + h_cut of its mean. Beyond that ball rho_i >= h_cut
(s_i <= s_max,i), so a voxel whose h is below h_cut gets its value from every splat with a
non-negligible share; voxels far from everything read h = h_cut (the grid saturates there).
A voxel is free when h >= h_free. The grid is a planning aid, not the safety argument:
every plan is checked against the exact barrier along its samples (shared.planning.path)
and the filter stays the last line.

Planar models (the unicycle) use a grid one voxel thick at their height.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numba
import numpy as np
from scipy import ndimage

from shared.maps.splatmap import SplatMap
from shared.osutil import clear_stale_numba_cache
from shared.safety.barrier_rows import _centre_rho
from shared.safety.cell_kernels import _cell_box
from shared.safety.risk import CENTRE_B2, avar_coeff, map_covariance_upper
from shared.safety.spatial_index import SpatialIndex

# numba's cache does not see edits of the modules compiled in here
clear_stale_numba_cache(__file__, ("shared.safety.barrier_rows", "shared.safety.cell_kernels", "shared.safety.risk"))


@numba.njit(cache=True, inline="always")
def _splat_box(mu0: float, mu1: float, mu2: float, R: float, lo: np.ndarray, res: float,
               dims: np.ndarray) -> tuple[int, int, int, int, int, int]:
    """The voxel index box [i0, i1] x [j0, j1] x [k0, k1] covering the ball of radius R at mu."""
    i0 = max(int(math.floor((mu0 - R - lo[0]) / res)), 0)
    i1 = min(int(math.ceil((mu0 + R - lo[0]) / res)), dims[0] - 1)
    j0 = max(int(math.floor((mu1 - R - lo[1]) / res)), 0)
    j1 = min(int(math.ceil((mu1 + R - lo[1]) / res)), dims[1] - 1)
    k0 = max(int(math.floor((mu2 - R - lo[2]) / res)), 0)
    k1 = min(int(math.ceil((mu2 + R - lo[2]) / res)), dims[2] - 1)
    return i0, i1, j0, j1, k0, k1


@numba.njit(cache=True, inline="always")
def _voxel_rho(d: np.ndarray,  # [N, >=9] rows mu (3), cov6 (6)
             var: np.ndarray,  # [N]
             i: int, w0: float, w1: float, w2: float, bb: float, c: float, r_v: float) -> float:
    """rho_i = |w| - c sqrt(w^T Sigma_i w / |w|^2 + var_i) - r_v of row i at the voxel w = mu_i - x away
    (bb = |w|^2); at the splat's centre (bb < CENTRE_B2) the barrier's value there (barrier_rows._centre_rho:
    -c sqrt(max_j Sigma_jj + var_i) - r_v) (the formula's u is undefined: a floor on bb gave any value in
    [-c sqrt(lambda_max + var_i), -c sqrt(var_i)] - r_v, up to c sqrt(lambda_max) above the barrier's).
    The field adds exp(-beta (rho_i - h_cut)) where rho_i < h_cut."""
    if bb < CENTRE_B2:
        return _centre_rho(d, var, i, c, r_v)
    q = (d[i, 3] * w0 * w0 + d[i, 6] * w1 * w1 + d[i, 8] * w2 * w2
         + 2.0 * (d[i, 4] * w0 * w1 + d[i, 5] * w0 * w2 + d[i, 7] * w1 * w2)) / bb
    return math.sqrt(bb) - c * math.sqrt(q + var[i]) - r_v


@numba.njit(cache=True, nogil=True)  # (nogil: the process's other threads, e.g. its heartbeat, run meanwhile)
def _accumulate(S, lo, res, dims, d, var, s_geo, c, r_v, beta, h_cut,  # type: ignore[no-untyped-def]
                mask, blk, bs, rows):
    """S[v] += exp(-beta (rho_i(x_v) - h_cut)) for every splat row i (in row order) and voxel v
    within its cut-off ball; d [N, >=9] rows mu (3), cov6 (6). With a mask (blk [.., .., ..]
    its any() over bs^3 blocks), only the voxels of the mask; a splat whose box meets no
    marked block is skipped; `rows` (ascending; empty: all) limits the rows visited. Per voxel
    the terms are added in row order either way."""
    masked = mask.shape[0] > 0
    some = rows.shape[0] > 0
    no_cut = np.zeros((0, 0, 0), np.bool_)  # (never written: the build's sums have no stop)
    for t in range(rows.shape[0] if some else d.shape[0]):
        i = rows[t] if some else t
        R = c * math.sqrt(s_geo[i] * s_geo[i] + var[i]) + r_v + h_cut
        i0, i1, j0, j1, k0, k1 = _splat_box(d[i, 0], d[i, 1], d[i, 2], R, lo, res, dims)
        if i0 > i1 or j0 > j1 or k0 > k1:
            continue
        if masked:
            hit = False
            for ba in range(i0 // bs, i1 // bs + 1):
                for bq in range(j0 // bs, j1 // bs + 1):
                    for bc in range(k0 // bs, k1 // bs + 1):
                        if blk[ba, bq, bc]:
                            hit = True
            if not hit:
                continue
        _add_row(S, 0, 0, 0, no_cut, math.inf, mask, d, var, i, R * R, i0, i1, j0, j1, k0, k1, lo, res, c, r_v,
                 beta, h_cut)


@numba.njit(cache=True, nogil=True, inline="always")
def _add_row(S, a0, q0, k0, cut, stop, mask, d, var, i, R2,  # type: ignore[no-untyped-def]
             i0, i1, j0, j1, l0, l1, lo, res, c, r_v, beta, h_cut):
    """Row i's terms exp(-beta (rho_i - h_cut)) added to S (indexed from voxel (a0, q0, k0)) at
    the voxels of the box [i0, i1] x [j0, j1] x [l0, l1] within its ball (R2 = R^2), only those
    of `mask` unless it is empty. A voxel whose sum is past `stop` already is flagged in `cut`
    instead (no term can make it free: the lazy field's decided blocks; the build's stop is inf)."""
    masked = mask.shape[0] > 0
    for a in range(i0, i1 + 1):
        w0 = d[i, 0] - (lo[0] + a * res)
        for b in range(j0, j1 + 1):
            w1 = d[i, 1] - (lo[1] + b * res)
            d01 = w0 * w0 + w1 * w1
            if d01 > R2:
                continue
            for k in range(l0, l1 + 1):
                if masked and not mask[a, b, k]:
                    continue
                w2 = d[i, 2] - (lo[2] + k * res)
                bb = d01 + w2 * w2
                if bb > R2:
                    continue
                if S[a - a0, b - q0, k - k0] > stop:
                    cut[a - a0, b - q0, k - k0] = True
                    continue
                rho = _voxel_rho(d, var, i, w0, w1, w2, bb, c, r_v)
                if rho < h_cut:
                    S[a - a0, b - q0, k - k0] += math.exp(-beta * (rho - h_cut))


@numba.njit(cache=True, nogil=True)
def _h_of_sums(S: np.ndarray, h_cut: float, beta: float) -> np.ndarray:  # S [K] -> h [K]
    out = np.empty(S.shape[0])
    for i in range(S.shape[0]):
        out[i] = h_cut - math.log1p(S[i]) / beta
    return out


def h_of_sums(S: np.ndarray, h_cut: float, beta: float) -> np.ndarray:  # S [...] -> h, the same shape
    """h = h_cut - log1p(S) / beta per voxel, with libm's log1p, as the lazy field's blocks
    (shared.planning.lazy_kernels) take it: numpy's log1p takes a SIMD form on AVX-512 machines that
    differs from libm's by an ulp at some voxels, and the lazy field must equal the grid bit for bit."""
    flat = np.ascontiguousarray(S, dtype=np.float64).reshape(-1)
    out: np.ndarray = _h_of_sums(flat, float(h_cut), float(beta)).reshape(np.shape(S))
    return out


@numba.njit(cache=True, nogil=True)
def _mark(mask, lo, res, dims, d, rows, R):  # type: ignore[no-untyped-def]
    """mask[v] = True for every voxel within R[t] of the mean of row rows[t]."""
    for t in range(rows.shape[0]):
        i = rows[t]
        i0, i1, j0, j1, k0, k1 = _splat_box(d[i, 0], d[i, 1], d[i, 2], R[t], lo, res, dims)
        R2 = R[t] * R[t]
        for a in range(i0, i1 + 1):
            w0 = d[i, 0] - (lo[0] + a * res)
            for b in range(j0, j1 + 1):
                w1 = d[i, 1] - (lo[1] + b * res)
                for k in range(k0, k1 + 1):
                    w2 = d[i, 2] - (lo[2] + k * res)
                    if w0 * w0 + w1 * w1 + w2 * w2 <= R2:
                        mask[a, b, k] = True


@numba.njit(cache=True, nogil=True)
def _rows_near(lo, hi, R, cls_lo, cls_cell, cls_dims, cls_off, cell_start, out):  # type: ignore[no-untyped-def]
    """The rows of a SpatialIndex (ascending) whose mean lies within R[k] of the box [lo, hi]
    (a superset: whole cells), class by class; out [N] receives them; returns their number."""
    n = 0
    for k in range(cls_lo.shape[0]):
        d1, d2 = cls_dims[k, 1], cls_dims[k, 2]
        ix0, ix1, iy0, iy1, iz0, iz1 = _cell_box(lo[0], hi[0], lo[1], hi[1], lo[2], hi[2], R[k], cls_lo[k, 0],
                                                 cls_lo[k, 1], cls_lo[k, 2], cls_cell[k], cls_dims[k, 0], d1, d2)
        for ix in range(ix0, ix1 + 1):
            for iy in range(iy0, iy1 + 1):
                base = cls_off[k] + (ix * d1 + iy) * d2
                for j in range(cell_start[base + iz0], cell_start[base + iz1 + 1]):
                    out[n] = j
                    n += 1
    return n


_BLOCK = 8  # voxels per block edge of the coarse mask of an update
_CHUNK_ROWS = 8192  # a build accumulates this many rows at a time, asking `cancelled` between chunks


class BuildCancelled(Exception):
    """A risk-grid build whose `cancelled()` said yes between two chunks (it was superseded)."""
_REBUILD_FRACTION = 0.4  # an update touching more of the grid than this recomputes it whole (same values)


@dataclass(frozen=True)
class GridSource:
    """The splat rows a grid accumulates, in a fixed order: `data` [N, >=9] (mu 3, cov6 6),
    `var` [N] pos_var, `s_geo` [N] the largest scale. From a SpatialIndex (its arrays, not
    copied: the planner's grid and barrier share them) or from a SplatMap (map order)."""

    data: np.ndarray
    var: np.ndarray
    s_geo: np.ndarray
    index: SpatialIndex | None = None  # the rows' spatial index (an update finds the rows near it)

    @staticmethod
    def of(src: SplatMap | SpatialIndex) -> GridSource:
        if isinstance(src, SpatialIndex):
            return GridSource(src.data, src.var, src.s_geo_rows, src)
        data = np.empty((len(src), 9))
        data[:, :3] = src.means
        data[:, 3:] = map_covariance_upper(src.quats, src.log_scales)
        var = np.zeros(len(src)) if src.pos_var is None else src.pos_var.astype(np.float64)
        return GridSource(data, var, np.exp(src.log_scales.max(axis=1).astype(np.float64)))


@dataclass
class RiskGrid:
    """h on the voxel centres lo + res * (i, j, k); free = h >= h_free."""

    lo: np.ndarray  # [3] centre of voxel (0, 0, 0) [m]
    res: float  # voxel edge [m]
    h: np.ndarray  # [nx, ny, nz] soft-min risk at the centres, saturated at h_cut [m]
    h_free: float  # threshold of a free voxel [m]
    h_cut: float  # saturation value (no splat within reach) [m]
    build_ms: float
    risk: tuple[float, float, float] = (math.nan, math.nan, math.nan)  # (eps, beta, r_v) it was built for
    recomputed: int = -1  # voxels an update recomputed (-1: built whole)

    @property
    def dims(self) -> tuple[int, int, int]:
        nx, ny, nz = self.h.shape
        return int(nx), int(ny), int(nz)

    @property
    def free(self) -> np.ndarray:
        return self.h >= self.h_free

    def index_of(self, p: np.ndarray) -> tuple[int, int, int] | None:
        """Voxel nearest to p [3], or None outside the grid."""
        ijk = np.rint((np.asarray(p, dtype=np.float64) - self.lo) / self.res).astype(np.int64)
        if np.any(ijk < 0) or np.any(ijk >= np.array(self.h.shape)):
            return None
        return int(ijk[0]), int(ijk[1]), int(ijk[2])

    def centre(self, ijk: np.ndarray) -> np.ndarray:
        c: np.ndarray = self.lo + np.asarray(ijk, dtype=np.float64) * self.res
        return c

    def sample(self, points: np.ndarray) -> np.ndarray:
        """Trilinear h at points [K, 3] (outside the grid: h_cut)."""
        pts = (np.atleast_2d(points) - self.lo) / self.res
        return np.asarray(ndimage.map_coordinates(self.h, pts.T, order=1, mode="constant", cval=self.h_cut))

    def clearance(self) -> np.ndarray:
        """Distance [m] from each free voxel centre to the nearest blocked one (0 when blocked)."""
        free = self.free
        if free.all():
            return np.full(free.shape, np.inf)
        d: np.ndarray = np.asarray(ndimage.distance_transform_edt(free)) * self.res
        return d


def build_risk_grid(source: SplatMap | SpatialIndex | GridSource, eps: float, beta: float, r_v: float,
                    lo: np.ndarray, hi: np.ndarray, res: float, h_free: float,
                    h_cut: float | None = None, cancelled: Callable[[], bool] | None = None) -> RiskGrid:
    """The risk grid over the box [lo, hi] (corners [3]) at voxel edge `res` [m].

    Splats whose cut-off ball misses the box add nothing; `h_cut` (default h_free + 4/beta + res)
    is where the grid saturates: values below it are the soft-min of every splat that matters.
    With `cancelled`, the rows are accumulated _CHUNK_ROWS at a time (in row order: the same
    values) and BuildCancelled is raised as soon as `cancelled()` is true between two chunks.
    """
    t0 = time.perf_counter()
    if not res > 0:
        raise ValueError(f"res: expected a positive voxel size, got {res}")
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    if np.any(hi < lo):
        raise ValueError(f"grid box: hi {hi.tolist()} is below lo {lo.tolist()}")
    h_cut = float(h_free + 4.0 / beta + res) if h_cut is None else float(h_cut)
    c = avar_coeff(eps)
    dims = np.maximum(np.floor((hi - lo) / res).astype(np.int64) + 1, 1)
    n_vox = int(np.prod(dims))
    if n_vox > 60_000_000:
        raise ValueError(f"grid: {dims.tolist()} voxels at res {res} m is too many (> 6e7): "
                         "raise res or shrink the box")
    src = source if isinstance(source, GridSource) else GridSource.of(source)
    S = np.zeros(tuple(int(d) for d in dims))
    none = np.zeros((0, 0, 0), np.bool_)
    n_rows = len(src.data)
    step = n_rows if cancelled is None else _CHUNK_ROWS
    for r0 in range(0, n_rows, max(step, 1)):
        if cancelled is not None and cancelled():
            raise BuildCancelled(f"risk grid build cancelled after {r0} of {n_rows} rows")
        rows = np.zeros(0, np.int64) if cancelled is None else np.arange(r0, min(r0 + step, n_rows), dtype=np.int64)
        _accumulate(S, lo, float(res), dims, src.data, src.var, src.s_geo, c, float(r_v), float(beta), h_cut,
                    none, none, _BLOCK, rows)
    # h = h_cut - log(1 + S') / beta: S' holds exp(-beta (rho - h_cut)) for rho < h_cut; the 1
    # stands in for the saturated remainder, so h <= h_cut everywhere and h -> soft-min below it
    h = h_of_sums(S, h_cut, beta)
    return RiskGrid(lo, float(res), h, float(h_free), h_cut, (time.perf_counter() - t0) * 1e3,
                    (float(eps), float(beta), float(r_v)))


def update_risk_grid(grid: RiskGrid, source: SpatialIndex | GridSource, var_old: np.ndarray) -> RiskGrid:
    """The grid of `source` from `grid`, built on a source with the same rows and geometry whose
    pos_var was `var_old` [N] (row order): only the voxels within the cut-off ball (old or new
    radius) of a row whose variance changed are recomputed, each from every row that reaches
    it, in the build's order. The result equals build_risk_grid(source, ...) on the same box,
    value for value (tests/planning/test_grid_update.py); `grid` is left as it was."""
    t0 = time.perf_counter()
    src = source if isinstance(source, GridSource) else GridSource.of(source)
    eps, beta, r_v = grid.risk
    if not math.isfinite(beta):
        raise ValueError("grid: built without its risk parameters; rebuild it")
    var_old = np.asarray(var_old, dtype=np.float64)
    if var_old.shape != src.var.shape:
        raise ValueError(f"var_old: expected {list(src.var.shape)}, got {list(var_old.shape)}")
    rows = np.flatnonzero(var_old != src.var)
    out = RiskGrid(grid.lo, grid.res, grid.h, grid.h_free, grid.h_cut, 0.0, grid.risk, 0)
    if len(rows) == 0:
        return out
    c = avar_coeff(eps)
    sg = src.s_geo[rows]
    R = c * np.sqrt(sg * sg + np.maximum(var_old[rows], src.var[rows])) + r_v + grid.h_cut
    dims = np.array(grid.h.shape, dtype=np.int64)
    mask = np.zeros(grid.h.shape, np.bool_)
    _mark(mask, grid.lo, grid.res, dims, src.data, rows.astype(np.int64), R)
    frac = float(mask.mean())
    if frac > _REBUILD_FRACTION:  # most voxels: recomputing all of them is cheaper (and the same)
        S = np.zeros(grid.h.shape)
        none = np.zeros((0, 0, 0), np.bool_)
        _accumulate(S, grid.lo, grid.res, dims, src.data, src.var, src.s_geo, c, r_v, beta, grid.h_cut,
                    none, none, _BLOCK, np.zeros(0, np.int64))
        out.h = h_of_sums(S, grid.h_cut, beta)
        out.recomputed = int(mask.size)
    elif frac > 0.0:
        nb = [-(-int(n) // _BLOCK) for n in dims]
        pad = np.zeros([n * _BLOCK for n in nb], np.bool_)
        pad[: dims[0], : dims[1], : dims[2]] = mask
        blk = pad.reshape(nb[0], _BLOCK, nb[1], _BLOCK, nb[2], _BLOCK).any(axis=(1, 3, 5))
        cand = np.zeros(0, np.int64)  # all rows
        ix = src.index
        if ix is not None:  # only the rows whose ball can reach the marked voxels
            where = np.argwhere(mask)
            box_lo = grid.lo + where.min(axis=0) * grid.res
            box_hi = grid.lo + where.max(axis=0) * grid.res
            Rk = c * ix.cls_smax + r_v + grid.h_cut + 1e-6  # + a margin for the cells' rounding
            buf = np.empty(ix.n_splats, np.int64)
            k = _rows_near(box_lo, box_hi, Rk, ix.cls_lo, ix.cls_cell, ix.cls_dims, ix.cls_off, ix.cell_start, buf)
            cand = np.sort(buf[:k])
        S = np.zeros(grid.h.shape)
        if ix is None or len(cand):  # (no row near the marked voxels: they saturate, S = 0)
            _accumulate(S, grid.lo, grid.res, dims, src.data, src.var, src.s_geo, c, r_v, beta, grid.h_cut,
                        mask, blk, _BLOCK, cand)
        h = grid.h.copy()
        h[mask] = h_of_sums(S[mask], grid.h_cut, beta)
        out.h = h
        out.recomputed = int(mask.sum())
    out.build_ms = (time.perf_counter() - t0) * 1e3
    return out
