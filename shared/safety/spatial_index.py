"""The spatial index of the safety barrier: splats in size classes, one uniform grid per class.

`SpatialIndex` is built once per map geometry and read by the certified fast barrier's kernels
(shared.safety.barrier.SafetyBarrier, shared.safety.barrier_kernels), by the planner's grids
and by the ground-truth contact checker (shared.safety.contact.CentreIndex). Why size
classes, and how a class's kappa_k bounds rho_i: shared.safety.barrier's docstring.

`shared_index` memory-maps the index's structure from a derived file of the map's base in a
host's map directory, so that the processes of a host share one copy.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any

import numpy as np

from shared.maps.mapfile import (
    derived_path,
    file_lock,
    mapped_base_digest,
    open_derived,
    write_derived,
)
from shared.maps.mapformat import MapFileError
from shared.maps.splatmap import SplatMap
from shared.safety.index_kernels import (
    _cell_keys,
    _class_bounds,
    _csr_starts,
    _largest_log_scale,
    _scatter_rows,
    _variance_rows,
)

CLASS_FACTOR = 2.0  # size classes: s_max bins of this ratio
_MAX_CELLS_PER_SPLAT = 8  # a class grid has at most this many cells per splat (+ 64)


def _pos_var64(splat_map: SplatMap) -> np.ndarray:
    """pos_var [N] (zeros when the map has none; float32 as stored: the kernels read it as float64)."""
    return np.zeros(len(splat_map)) if splat_map.pos_var is None else np.asarray(splat_map.pos_var)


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

    The build is a few numba passes over the map's float32 arrays (shared.safety.index_kernels:
    the CSR by a counting sort, each row written as its splat is read): ~1.5-2.5 s at 6M splats
    on the shared 2-core machine, 9.8-22 s for the numpy build it replaced, with the same
    structure (tests/safety/test_spatial_index_build.py).
    """

    def __init__(self, splat_map: SplatMap, cell_size: float | None = None,
                 class_factor: float = CLASS_FACTOR) -> None:
        if len(splat_map) == 0:
            raise ValueError("splat_map: the map has no splats")
        if not class_factor > 1.0:
            raise ValueError(f"class_factor: expected a ratio > 1, got {class_factor}")
        self.cell_size_arg = cell_size
        self.class_factor = float(class_factor)
        means = np.ascontiguousarray(splat_map.means)  # (float32: read as float64 by the kernels)
        log_scales = np.ascontiguousarray(splat_map.log_scales)
        n = len(means)
        s_geo = np.empty(n)
        _largest_log_scale(log_scales, s_geo)
        s_geo = np.exp(s_geo)  # = scales.max(axis=1): lambda_max(Sigma) = s_geo^2
        s0 = max(float(s_geo.min()), 1e-9)
        cls = np.floor(np.log(np.maximum(s_geo, s0) / s0) / math.log(class_factor) + 1e-12).astype(np.int64)
        present = np.flatnonzero(np.bincount(cls))
        dense = np.full(int(present[-1]) + 1, -1, np.int64)
        dense[present] = np.arange(len(present))
        cls = dense[cls]
        lo_k, hi_k, count_k, smax_k = _class_bounds(means, cls, s_geo, len(present))
        self.lo_all = lo_k.min(axis=0)
        self.hi_all = hi_k.max(axis=0)
        cells = np.empty(len(present))
        dims = np.empty((len(present), 3), np.int64)
        for j in range(len(present)):
            ext = np.maximum(hi_k[j] - lo_k[j], 1e-6)
            n_j, smk = int(count_k[j]), float(smax_k[j])
            if j == 0 and cell_size is not None:
                h = float(cell_size)
            else:
                spacing = (np.prod(np.maximum(ext, 2.0 * smk)) / n_j) ** (1.0 / 3.0)
                h = max(2.0 * smk, spacing, float(ext.max()) / 1024.0)
            while True:
                d = np.maximum(np.ceil(ext / h).astype(np.int64) + 1, 1)
                if np.prod(d) <= _MAX_CELLS_PER_SPLAT * n_j + 64:
                    break
                h *= 1.25
            cells[j], dims[j] = h, d
        n_cells = np.prod(dims, axis=1)
        base = np.concatenate([[0], np.cumsum(n_cells)[:-1]]).astype(np.int64)  # the first key of each class
        # the CSR by a counting sort on key = base_k + cell: the stable argsort of the key, without the sort
        key, count = _cell_keys(means, cls, lo_k, cells, dims, base, int(n_cells.sum()))
        del cls
        first = np.zeros(len(count) + 1, np.int64)
        np.cumsum(count, out=first[1:])
        del count
        self.order = np.empty(n, np.int64)  # data row r is splat order[r] of the map
        self.data = np.empty((n, 9))
        self.s_geo_rows = np.empty(n)  # the largest scale of each row [m]
        _scatter_rows(key, first[:-1], means, np.ascontiguousarray(splat_map.quats), log_scales, s_geo, self.order,
                      self.data, self.s_geo_rows)
        del key
        # CSR: cell_start[off_k + c] is the first row (in `data`) of cell c of class k
        self.cell_start = np.empty(len(first) - 1 + len(present), np.int64)
        _csr_starts(first, base, n_cells, self.cell_start)
        self.cls_lo = np.ascontiguousarray(lo_k - 1e-9)
        self.cls_cell = cells
        self.cls_dims = np.ascontiguousarray(dims)
        self.cls_off = base + np.arange(len(present))  # each class's CSR has prod(d) + 1 entries
        self.cls_count = np.array(count_k)
        self._geometry = _geometry_of(splat_map)
        self._set_scale_range(splat_map)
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
        self._set_scale_range(splat_map)
        self._set_var(_pos_var64(splat_map))
        return self

    def _set_scale_range(self, splat_map: SplatMap) -> None:
        """The smallest scale of any splat and the largest s_geo (the barrier's derivative bounds)."""
        self.s_min_geo = float(np.exp(np.float64(splat_map.log_scales.min())))
        self.s_geo_max = float(self.s_geo_rows.max())

    def _set_var(self, pos_var: np.ndarray) -> None:
        """The variance part from pos_var [N] (map order; read as float64), in one pass."""
        var, cls_smax = np.empty(self.n_splats), np.empty(self.n_classes)
        v_min, bad = _variance_rows(self.order, np.ascontiguousarray(pos_var), self.s_geo_rows, self.cls_count, var,
                                    cls_smax)
        if bad >= 0:
            raise ValueError(f"pos_var: expected finite values >= 0, got {float(pos_var[bad])} at splat {bad}")
        self.var, self.cls_smax = var, cls_smax
        self.s_max = float(self.cls_smax.max())
        # s_i(p) = sqrt(u^T Sigma_i u + sigma_i^2) >= s_lo for every splat and direction
        self.s_lo = math.sqrt(self.s_min_geo ** 2 + v_min)

    # -- the geometry and pos_var-only updates ----------------------------------------------
    def same_geometry(self, splat_map: SplatMap) -> bool:
        """Whether `splat_map` has the geometry this index was built from (bitwise)."""
        return _same_geometry(self._geometry, _geometry_of(splat_map))

    def with_pos_var(self, pos_var: np.ndarray | None) -> SpatialIndex:
        """This index's structure (shared, not copied) with another pos_var [N] (map order)."""
        pv = np.zeros(self.n_splats) if pos_var is None else np.asarray(pos_var)
        if pv.dtype not in (np.float32, np.float64):  # (float32 as a map stores it: read as float64)
            pv = pv.astype(np.float64)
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
