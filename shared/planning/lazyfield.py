"""The risk field of the planner's grid, evaluated only where the search goes.

    field = LazyRiskField(index, eps, beta, r_v, lo, hi, res, h_free)   # nothing evaluated yet
    free = LazyFree(field)                                              # one plan's free set
    vox, expanded = free.search(start_ijk, goal_ijk, h_weight)          # A*, evaluating blocks on touch
    field2 = field.updated(index2, var_old)                             # pos_var changed: stale blocks dropped

The voxels, their centres lo + res (i, j, k) and the values are those of
shared.planning.grid.build_risk_grid on the same box: the box is cut into blocks of B^3 voxels
(B x B x 1 for a planar grid) and a block's h is computed the first time the search (A*, its
clearance penalty, string pulling, smoothing, snapping) reads one of its voxels, from the
rows of the spatial index whose cut-off ball R_i = c_eps sqrt(s_i^2 + pos_var_i) + r_v + h_cut
can reach the block (a superset from the index's cells, sorted into row order): each voxel
sums exactly the build's terms in the build's order (tests/planning/test_lazyfield.py).

The clearance penalty w (1 - d / d_pref) clipped to [0, w] (shared.planning.search), d the
distance to the nearest blocked voxel, only needs the voxels closer than d_pref: it is found
by scanning the offsets in order of distance (the first blocked one is the nearest), which is
the Euclidean distance transform's value wherever it matters (d < d_pref).

A map version that only changes pos_var of some rows (the same index structure) keeps every
block farther than the rows' balls (old or new radius, the larger) and drops the others, and
the penalties within d_pref of them: `updated` costs O(changed rows), the replan then
re-evaluates only the dropped blocks it touches. The field is a planning aid like the grid:
every plan is still checked against the exact barrier (shared.planning.path).
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
from scipy import ndimage

from shared.planning.lazy_kernels import _astar_lazy, _drop_blocks, _ensure_box, _ensure_cells
from shared.safety.risk import avar_coeff
from shared.safety.spatial_index import SpatialIndex

BLOCK = 4  # voxels per block edge (3D): 4^3 read ~25% faster than 8^3 per route (benchmarks.planning_lazy --block)
BLOCK_PLANAR = 8  # planar grids: 8 x 8 x 1


def _offsets(res: float, pref: float, planar: bool) -> tuple[np.ndarray, np.ndarray]:
    """The voxel offsets closer than pref [m], nearest first, and their distances (the EDT's
    sqrt(n) res)."""
    r = max(int(math.floor(pref / res)), 0)
    rz = 0 if planar else r
    o = np.array([(x, y, z) for x in range(-r, r + 1) for y in range(-r, r + 1) for z in range(-rz, rz + 1)],
                 dtype=np.int64).reshape(-1, 3)
    dist = np.sqrt((o * o).sum(axis=1).astype(np.float64)) * res
    keep = dist < pref
    order = np.argsort(dist[keep], kind="stable")
    return np.ascontiguousarray(o[keep][order]), np.ascontiguousarray(dist[keep][order])


class LazyRiskField:
    """build_risk_grid's values on its box, a block at a time on first read; see the module
    docstring. `h` is the dense array (zeros where not evaluated: read it through `ensure`)."""

    def __init__(self, index: SpatialIndex, eps: float, beta: float, r_v: float, lo: np.ndarray, hi: np.ndarray,
                 res: float, h_free: float, h_cut: float | None = None, clearance_pref: float = 0.35,
                 w_clear: float = 3.0, block: int | None = None) -> None:
        if not res > 0:
            raise ValueError(f"res: expected a positive voxel size, got {res}")
        lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
        if np.any(hi < lo):
            raise ValueError(f"grid box: hi {hi.tolist()} is below lo {lo.tolist()}")
        self.index = index
        self.lo, self.res, self.h_free = lo, float(res), float(h_free)
        self.h_cut = float(h_free + 4.0 / beta + res) if h_cut is None else float(h_cut)
        self.risk = (float(eps), float(beta), float(r_v))
        self.c = avar_coeff(eps)
        dims = np.maximum(np.floor((hi - lo) / res).astype(np.int64) + 1, 1)
        if int(np.prod(dims)) > 60_000_000:
            raise ValueError(f"grid: {dims.tolist()} voxels at res {res} m is too many (> 6e7): "
                             "raise res or shrink the box")
        self._dims = dims
        edge = (BLOCK_PLANAR if dims[2] == 1 else BLOCK) if block is None else block
        self.bsz = np.minimum(np.full(3, int(edge), np.int64), dims)
        nb = -(-dims // self.bsz)
        # zeros (calloc): the pages of blocks never read are never mapped
        self.h = np.zeros(tuple(int(x) for x in dims))
        self.done = np.zeros(tuple(int(x) for x in nb), np.int8)  # 0 not yet, 1 free by its bound, 2 exact, 3 decided
        self.sat = np.zeros(self.h.shape, np.bool_)  # decided blocks' voxels holding an upper bound < h_free
        self._bix = np.zeros((3, int(dims.max())), np.int64)  # voxel index -> block index, per axis
        for ax in range(3):
            self._bix[ax, : dims[ax]] = np.arange(dims[ax]) // self.bsz[ax]
        beta = float(beta)
        # a partial sum past this blocks its voxel for good (lazy_kernels: ~1e-6 / beta below h_free)
        self.S_stop = (math.expm1(beta * (self.h_cut - self.h_free)) * (1.0 + 1e-6) + 1e-6
                       if self.h_cut > self.h_free else math.inf)
        self.pen = np.zeros(self.h.shape)
        self.pen_done = np.zeros(self.h.shape, np.bool_)
        self.clearance_pref, self.w_clear = float(clearance_pref), float(w_clear)
        self.offs, self.dist = _offsets(self.res, self.clearance_pref, bool(dims[2] == 1))
        self.counts = np.zeros(2, np.int64)  # blocks evaluated, voxels made exact one at a time
        self.build_ms = 0.0
        self.recomputed = -1
        self._buf = np.empty(index.n_splats, np.int64)

    # -- RiskGrid's interface (what the planner reads) -------------------------------------
    @property
    def dims(self) -> tuple[int, int, int]:
        return int(self._dims[0]), int(self._dims[1]), int(self._dims[2])

    @property
    def blocks_evaluated(self) -> int:
        """Blocks read (free by their bound, or exact)."""
        return int(np.count_nonzero(self.done))

    @property
    def blocks_exact(self) -> int:
        return int(np.count_nonzero(self.done == 2))

    @property
    def blocks_decided(self) -> int:
        """Blocks whose blocked voxels may hold an upper bound < h_free (their sums stopped early)."""
        return int(np.count_nonzero(self.done == 3))

    def _F(self) -> tuple:  # type: ignore[type-arg]
        ix = self.index
        Rk = self.c * ix.cls_smax + self.risk[2] + self.h_cut + 1e-6  # + a margin for the cells' rounding
        return (self.h, self.done, self.lo, self._dims, self.bsz, ix.data, ix.var, ix.s_geo_rows, ix.cls_lo,
                ix.cls_cell, ix.cls_dims, ix.cls_off, ix.cell_start, Rk, self._buf, self.counts, self.sat, self._bix)

    def _P(self) -> tuple[float, ...]:
        reach = float(np.abs(self.offs).max()) if len(self.offs) else 0.0
        return (self.res, self.c, self.risk[2], self.risk[1], self.h_cut, self.h_free, self.w_clear,
                max(self.clearance_pref, 1e-9), self.S_stop, reach)

    def ensure(self, i0: int, i1: int, j0: int, j1: int, k0: int, k1: int, exact: bool = True) -> None:
        """Evaluate every block meeting the voxel box [i0, i1] x [j0, j1] x [k0, k1] (clipped);
        `exact`: the build's values (else a block may hold its lower bound, when >= h_free, and a
        blocked voxel an upper bound < h_free)."""
        d = self._dims
        i0, j0, k0 = max(i0, 0), max(j0, 0), max(k0, 0)
        i1, j1, k1 = min(i1, int(d[0]) - 1), min(j1, int(d[1]) - 1), min(k1, int(d[2]) - 1)
        if i0 <= i1 and j0 <= j1 and k0 <= k1:
            _ensure_box(self._F(), self._P(), i0, i1, j0, j1, k0, k1, exact)

    def index_of(self, p: np.ndarray) -> tuple[int, int, int] | None:
        ijk = np.rint((np.asarray(p, dtype=np.float64) - self.lo) / self.res).astype(np.int64)
        if np.any(ijk < 0) or np.any(ijk >= self._dims):
            return None
        return int(ijk[0]), int(ijk[1]), int(ijk[2])

    def centre(self, ijk: np.ndarray) -> np.ndarray:
        c: np.ndarray = self.lo + np.asarray(ijk, dtype=np.float64) * self.res
        return c

    def sample(self, points: np.ndarray) -> np.ndarray:
        """Trilinear h at points [K, 3] (outside the grid: h_cut), as RiskGrid.sample wherever the
        value is below h_free (there every corner is exact); elsewhere possibly a lower bound
        >= h_free (corners free by their block's bound): the same comparisons with h_free. (A
        corner holding an upper bound, below h_free, makes the point's corners exact first.)"""
        pts = (np.atleast_2d(points) - self.lo) / self.res
        if not len(pts):
            return np.empty(0)
        f = np.floor(pts).astype(np.int64)
        F, P = self._F(), self._P()
        capped = _ensure_cells(F, P, f, False)
        out = np.asarray(ndimage.map_coordinates(self.h, pts.T, order=1, mode="constant", cval=self.h_cut))
        low = (out < self.h_free) | capped
        if low.any():  # a bound in the mix may decide wrongly: the exact values decide
            _ensure_cells(F, P, np.ascontiguousarray(f[low]), True)
            out[low] = ndimage.map_coordinates(self.h, pts[low].T, order=1, mode="constant", cval=self.h_cut)
        return out

    def all_free(self, points: np.ndarray, chunk: int = 32) -> bool:
        """np.all(self.sample(points) >= h_free) for points [K, 3] along a segment, read in order a
        chunk at a time and stopping at the first point that stays below h_free once its corners are
        exact: the same answer (a point's value, once its corners are exact, is the build's, whatever
        else was read), without the reads past the first blocked point (string pulling's long
        segments cross walls)."""
        pts_all = (np.atleast_2d(points) - self.lo) / self.res
        F, P = self._F(), self._P()
        for c0 in range(0, len(pts_all), chunk):
            pts = pts_all[c0:c0 + chunk]
            f = np.floor(pts).astype(np.int64)
            capped = _ensure_cells(F, P, f, False)
            out = np.asarray(ndimage.map_coordinates(self.h, pts.T, order=1, mode="constant", cval=self.h_cut))
            for t in np.flatnonzero((out < self.h_free) | capped):  # a bound in the mix: the exact values decide
                _ensure_cells(F, P, np.ascontiguousarray(f[t:t + 1]), True)
                v = ndimage.map_coordinates(self.h, pts[t:t + 1].T, order=1, mode="constant", cval=self.h_cut)
                if not float(v[0]) >= self.h_free:
                    return False
        return True

    # -- pos_var updates ---------------------------------------------------------------------
    def updated(self, index: SpatialIndex, var_old: np.ndarray) -> LazyRiskField:
        """The field of `index` (the same structure as this field's, another pos_var; var_old [N]
        the rows' pos_var this field was evaluated with): this field's storage, taken over (do
        not use this one after), with the blocks within the changed rows' balls dropped."""
        t0 = time.perf_counter()
        if index.data is not self.index.data:
            raise ValueError("index: another structure (geometry changed): build a new field")
        var_old = np.asarray(var_old, dtype=np.float64)
        if var_old.shape != index.var.shape:
            raise ValueError(f"var_old: expected {list(index.var.shape)}, got {list(var_old.shape)}")
        out = object.__new__(LazyRiskField)
        out.__dict__.update(self.__dict__)
        out.index = index
        rows = np.flatnonzero(var_old != index.var).astype(np.int64)
        dropped = 0
        if len(rows):
            sg = index.s_geo_rows[rows]
            R = self.c * np.sqrt(sg * sg + np.maximum(var_old[rows], index.var[rows])) + self.risk[2] + self.h_cut
            halo = int(len(self.offs) and np.abs(self.offs).max())
            dropped = int(_drop_blocks(self.done, self.pen_done, self.lo, self.res, self._dims, self.bsz, index.data,
                                       rows, R, halo))
        out.recomputed = dropped
        out.build_ms = (time.perf_counter() - t0) * 1e3
        return out


class LazyFree:
    """One plan's free set on a LazyRiskField: h >= h_free, less the voxels the plan's repairs
    block. Indexing as the planner indexes its boolean array: free[i, j, k], free[slices]
    (evaluated first), free[...] = False (block), free[i, j, k] = True (unblock)."""

    def __init__(self, field: LazyRiskField) -> None:
        self.field = field
        self.blocked = np.zeros(field.h.shape, np.bool_)
        self._repaired = False

    def _box(self, key: tuple[Any, ...]) -> tuple[slice, ...]:
        return tuple(k if isinstance(k, slice) else slice(int(k), int(k) + 1) for k in key)

    def __getitem__(self, key: tuple[Any, ...]) -> Any:  # a bool, or the box's [.., .., ..]
        box = self._box(key)
        d = self.field.dims
        rng = [s.indices(n) for s, n in zip(box, d, strict=True)]
        self.field.ensure(rng[0][0], rng[0][1] - 1, rng[1][0], rng[1][1] - 1, rng[2][0], rng[2][1] - 1)
        sub = (self.field.h[box] >= self.field.h_free) & ~self.blocked[box]
        if all(not isinstance(k, slice) for k in key):
            return bool(sub.reshape(-1)[0])
        return sub

    def __setitem__(self, key: tuple[Any, ...], value: bool) -> None:
        self.blocked[key] = not value
        self._repaired = True

    def search(self, start: tuple[int, int, int], goal: tuple[int, int, int], h_weight: float,
               max_expand: int = 20_000_000) -> tuple[np.ndarray, int]:
        """A* as shared.planning.search.astar (the clearance penalty of the free set as it is now)."""
        f = self.field
        if self._repaired:  # blocked voxels change the penalties: this search's own
            pen, pen_done = np.zeros(f.h.shape), np.zeros(f.h.shape, np.bool_)
        else:  # the field's: kept between plans
            pen, pen_done = f.pen, f.pen_done
        path, expanded = _astar_lazy(f._F(), f._P(), self.blocked, pen, pen_done, f.offs, f.dist,
                                     np.asarray(start, dtype=np.int64), np.asarray(goal, dtype=np.int64),
                                     int(max_expand), float(h_weight))
        return np.asarray(path), int(expanded)
