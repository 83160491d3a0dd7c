"""Ground-truth robot-splat contact: is the robot ball (radius r) touching any splat ellipsoid.

The splats are the solid k-sigma ellipsoids of shared.safety.ellipsoid (Eberly's exact
point-ellipsoid distance, negative inside).

`GroundTruthContact` answers "is the robot ball (radius r) touching any splat" exactly,
checking only splats whose centre can matter: sd_i(p) >= |p - c_i| - max_j e_ij, so with
an upper bound U on the minimum (the exact distance of the nearest centres found), only
splats with |p - c_i| <= U + max_j e_ij need the exact distance. The splats are looked up
in the safety barrier's spatial index structure (shared.safety.spatial_index.SpatialIndex:
size classes by the largest scale, one uniform grid per class), scanned per class within
U + k_sigma * (the class's largest scale). For a map memory-mapped from a host map directory
that structure is the derived file the safety service and the planner share
(`shared_index`), and rotations and radii are computed from the mapped float32 columns for
the candidates only: the simulator holds no copy of the map of its own (at 6M splats the
KD-trees and float64 arrays it held were 1.7 GB).
"""

from __future__ import annotations

import math
import threading
from pathlib import Path

import numpy as np
from numba import njit

from shared.maps.mapfile import mapped_base_file
from shared.maps.splatmap import SplatMap, quat_to_rotmat
from shared.osutil import clear_stale_numba_cache
from shared.safety.ellipsoid import DEFAULT_K_SIGMA, _signed_distance_one, ellipsoid_distance, splat_radii
from shared.safety.spatial_index import SpatialIndex, shared_index

# numba's cache does not see edits of the modules compiled in here
clear_stale_numba_cache(__file__, ("shared.safety.ellipsoid",))


@njit(cache=True, nogil=True)
def _near_rows(p0: float, p1: float, p2: float, R: np.ndarray, cls_lo: np.ndarray, cls_cell: np.ndarray,
               cls_dims: np.ndarray, cls_off: np.ndarray, cell_start: np.ndarray, data: np.ndarray,
               out: np.ndarray) -> int:
    """The index rows of class k whose centre is within R[k] of p (R[k] < 0: none), ascending
    per class, into `out`; their number, or minus the room needed when `out` is too small
    (nothing is left out then: the caller grows `out` and asks again)."""
    n = 0
    need = 0
    for k in range(cls_lo.shape[0]):
        r = R[k]
        if r < 0.0:
            continue
        h = cls_cell[k]
        d0, d1, d2 = cls_dims[k, 0], cls_dims[k, 1], cls_dims[k, 2]
        ix0 = max(0, int(math.floor((p0 - r - cls_lo[k, 0]) / h)))
        ix1 = min(d0 - 1, int(math.floor((p0 + r - cls_lo[k, 0]) / h)))
        iy0 = max(0, int(math.floor((p1 - r - cls_lo[k, 1]) / h)))
        iy1 = min(d1 - 1, int(math.floor((p1 + r - cls_lo[k, 1]) / h)))
        iz0 = max(0, int(math.floor((p2 - r - cls_lo[k, 2]) / h)))
        iz1 = min(d2 - 1, int(math.floor((p2 + r - cls_lo[k, 2]) / h)))
        if ix1 < ix0 or iy1 < iy0 or iz1 < iz0:
            continue
        r2 = r * r
        off = cls_off[k]
        for ix in range(ix0, ix1 + 1):
            for iy in range(iy0, iy1 + 1):
                base = off + (ix * d1 + iy) * d2
                for j in range(cell_start[base + iz0], cell_start[base + iz1 + 1]):
                    w0, w1, w2 = data[j, 0] - p0, data[j, 1] - p1, data[j, 2] - p2
                    if w0 * w0 + w1 * w1 + w2 * w2 <= r2:
                        if n < out.shape[0]:
                            out[n] = j
                            n += 1
                        need += 1
    return n if need == n else -need



@njit(cache=True, nogil=True, error_model="numpy")  # x / 0 -> inf or nan, as numpy
def _clearance_kernel(p: np.ndarray, lo: np.ndarray, hi: np.ndarray, cls_lo: np.ndarray, cls_cell: np.ndarray,
                      cls_dims: np.ndarray, cls_off: np.ndarray, cell_start: np.ndarray, data: np.ndarray,
                      order: np.ndarray, cls_rmax: np.ndarray, means: np.ndarray, quats: np.ndarray,
                      log_scales: np.ndarray, k_sigma: float, n_upper: int, buf: np.ndarray) -> tuple[float, int, int]:
    """GroundTruthContact._clearance_one in one compiled call with the GIL released: (min signed
    distance, its splat, 0), or (0, -1, room needed) when `buf` is too small for a candidate list."""
    p0, p1, p2 = p[0], p[1], p[2]
    ncls = cls_cell.shape[0]
    reach = 0.0
    for i in range(3):
        a = max(abs(p[i] - lo[i]), abs(p[i] - hi[i]))
        reach += a * a
    reach = math.sqrt(reach) + 1.0
    rk = np.empty(ncls)
    rad = cls_cell[0]
    while True:  # an upper bound: the nearest centres within a growing radius
        rk[:] = rad
        n = _near_rows(p0, p1, p2, rk, cls_lo, cls_cell, cls_dims, cls_off, cell_start, data, buf)
        if n < 0:
            return 0.0, -1, -n
        if n > 0 or rad > reach:
            break
        rad *= 2.0
    best, best_i = math.inf, -1
    if n > n_upper:  # the n_upper nearest centres
        d2 = np.empty(n)
        for a in range(n):
            j = buf[a]
            w0, w1, w2 = data[j, 0] - p0, data[j, 1] - p1, data[j, 2] - p2
            d2[a] = w0 * w0 + w1 * w1 + w2 * w2
        for _ in range(n_upper):
            a = int(np.argmin(d2))
            d2[a] = math.inf
            i = order[buf[a]]
            sd = _signed_distance_one(p0, p1, p2, means[i], quats[i], log_scales[i], k_sigma)
            if sd < best:
                best, best_i = sd, i
    else:
        for a in range(n):
            i = order[buf[a]]
            sd = _signed_distance_one(p0, p1, p2, means[i], quats[i], log_scales[i], k_sigma)
            if sd < best:
                best, best_i = sd, i
    # every splat that can be closer: |p - c_i| <= U + (its class's largest radius)
    for k in range(ncls):
        rk[k] = (best + cls_rmax[k]) * (1 + 1e-12) + 1e-12
    n = _near_rows(p0, p1, p2, rk, cls_lo, cls_cell, cls_dims, cls_off, cell_start, data, buf)
    if n < 0:
        return 0.0, -1, -n
    for a in range(n):
        i = order[buf[a]]
        sd = _signed_distance_one(p0, p1, p2, means[i], quats[i], log_scales[i], k_sigma)
        if sd < best:
            best, best_i = sd, i
    return best, best_i, 0


class CentreIndex:
    """The splats whose centre lies within a radius of a point, looked up in the structure of the
    safety barrier's spatial index (shared.safety.spatial_index.SpatialIndex: size classes by the
    largest scale, one uniform grid per class; `data[:, :3]` are the centres in float64, `order`
    maps index rows to splats). For a map memory-mapped from a base file of a host map
    directory the structure is the derived file safety and the planner map (`shared_index`):
    holding it costs no memory of its own. `s_geo_max[k]`: the largest scale in class k."""

    def __init__(self, splat_map: SplatMap, map_dir: str | Path | None = None) -> None:
        base = mapped_base_file(splat_map)
        if base is not None:
            ix = shared_index(splat_map, map_dir if map_dir is not None else base.parent)
        else:
            ix = SpatialIndex(splat_map)
        self.n = len(splat_map)
        # the structure only (the index's variance part is not needed here)
        self.cls_lo, self.cls_cell, self.cls_dims = ix.cls_lo, ix.cls_cell, ix.cls_dims
        self.cls_off, self.cell_start, self.data, self.order = ix.cls_off, ix.cell_start, ix.data, ix.order
        starts = np.concatenate([[0], np.cumsum(ix.cls_count)[:-1]]).astype(np.int64)
        self.s_geo_max = np.maximum.reduceat(np.asarray(ix.s_geo_rows), starts)
        self.lo, self.hi = np.asarray(ix.lo_all, dtype=np.float64), np.asarray(ix.hi_all, dtype=np.float64)
        self._buf = np.empty(1024, dtype=np.int64)
        self._buf_lock = threading.Lock()

    @property
    def n_classes(self) -> int:
        return len(self.cls_cell)

    def rows(self, p: np.ndarray, R: np.ndarray | float) -> np.ndarray:
        """Index rows (not splat ids) of class k whose centre is within R[k] of p [3] (|c - p|^2 <= R^2
        in float64; R[k] < 0: none of class k); R a number: the same for every class."""
        Rk = np.ascontiguousarray(np.broadcast_to(np.asarray(R, dtype=np.float64), (self.n_classes,)))
        with self._buf_lock:
            while True:
                n = _near_rows(float(p[0]), float(p[1]), float(p[2]), Rk, self.cls_lo, self.cls_cell,
                               self.cls_dims, self.cls_off, self.cell_start, self.data, self._buf)
                if n >= 0:
                    return self._buf[:n].copy()
                self._buf = np.empty(max(-n, 2 * len(self._buf)), dtype=np.int64)

    def within(self, p: np.ndarray, r: float) -> np.ndarray:
        """Splat ids (ascending) whose centre is within r of p [3]: |mu - p|^2 <= r^2 in float64."""
        return np.sort(self.order[self.rows(np.asarray(p, dtype=np.float64).reshape(3), float(r))])


class GroundTruthContact:
    """Exact clearance of a robot ball (radius r_robot) to the k-sigma splat ellipsoids.

    clearance(p) = min_i sd_i(p) - r_robot (negative: in contact), over ALL splats, but
    only splats that could attain the minimum are evaluated (see module docstring).
    `map_dir`: where the index structure is shared (default: the directory of the base file
    the map is mapped from, if it is).
    """

    def __init__(self, splat_map: SplatMap, r_robot: float, k_sigma: float = DEFAULT_K_SIGMA,
                 n_upper: int = 8, map_dir: str | Path | None = None) -> None:
        if not (np.isfinite(r_robot) and r_robot >= 0):
            raise ValueError(f"r_robot: expected a non-negative number, got {r_robot}")
        if not (np.isfinite(k_sigma) and k_sigma > 0):
            raise ValueError(f"k_sigma: expected a positive number, got {k_sigma}")
        if len(splat_map) == 0:
            raise ValueError("splat_map: expected at least one splat")
        self.r_robot = float(r_robot)
        self.k_sigma = float(k_sigma)
        self.map = splat_map  # its float32 columns (memory maps of the host's file, when mapped)
        self.n = len(splat_map)
        self.n_upper = max(1, min(int(n_upper), self.n))
        self.index = CentreIndex(splat_map, map_dir)
        # the largest k-sigma radius per class, rounded up (sd_i >= |p - c_i| - that)
        self._cls_rmax = self.k_sigma * self.index.s_geo_max * (1 + 1e-12)

    def _geometry(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(centres [M, 3], rotations [M, 3, 3], k-sigma radii [M, 3]) of the splats `ids`, float64."""
        m = self.map
        q = np.asarray(m.quats[ids], dtype=np.float64)
        q = q / np.linalg.norm(q, axis=1, keepdims=True)
        radii = splat_radii(np.exp(np.asarray(m.log_scales[ids], dtype=np.float64)), self.k_sigma)
        return np.asarray(m.means[ids], dtype=np.float64), quat_to_rotmat(q), radii

    def signed_distances(self, p: np.ndarray, index: np.ndarray) -> np.ndarray:
        """Signed distance from p [3] (or [len(index), 3]) to the splats `index`."""
        c, R, e = self._geometry(np.asarray(index, dtype=np.int64))
        return ellipsoid_distance(p, c, R, e).signed

    def _clearance_one(self, p: np.ndarray) -> tuple[float, int]:
        """The compiled kernel (no GIL held: the simulator's tick thread runs beside it)."""
        ix = self.index
        m = self.map
        p = np.ascontiguousarray(p, dtype=np.float64)
        with ix._buf_lock:
            while True:
                best, best_i, need = _clearance_kernel(
                    p, ix.lo, ix.hi, ix.cls_lo, ix.cls_cell, ix.cls_dims, ix.cls_off, ix.cell_start, ix.data,
                    ix.order, self._cls_rmax, m.means, m.quats, m.log_scales, self.k_sigma, self.n_upper, ix._buf)
                if need == 0:
                    return float(best), int(best_i)
                ix._buf = np.empty(max(need, 2 * len(ix._buf)), dtype=np.int64)

    def _clearance_one_numpy(self, p: np.ndarray) -> tuple[float, int]:
        """The vectorised numpy path (the reference the kernel is tested against).
        An upper bound U: the exact distance of the nearest centres within a growing radius."""
        ix = self.index
        reach = float(np.linalg.norm(np.maximum(np.abs(p - ix.lo), np.abs(p - ix.hi)))) + 1.0
        r = float(ix.cls_cell[0])
        while True:
            rows = ix.rows(p, r)
            if len(rows) or r > reach:
                break
            r *= 2.0
        if len(rows) > self.n_upper:
            d2 = ((np.asarray(ix.data[rows, :3]) - p) ** 2).sum(axis=1)
            rows = rows[np.argpartition(d2, self.n_upper - 1)[: self.n_upper]]
        ids = ix.order[rows]
        sd = self.signed_distances(p, ids)
        j = int(np.argmin(sd))
        best, best_i = float(sd[j]), int(ids[j])
        # every splat that can be closer: |p - c_i| <= U + (its class's largest radius)
        R = best + self._cls_rmax
        cand = ix.order[ix.rows(p, R * (1 + 1e-12) + 1e-12)]
        if len(cand):
            sdc = self.signed_distances(p, cand)
            j = int(np.argmin(sdc))
            if sdc[j] < best:
                best, best_i = float(sdc[j]), int(cand[j])
        return best, best_i

    def clearance_batch(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """points [K, 3] -> (clearance [K] in metres, index [K] of the closest splat)."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        best = np.empty(len(pts))
        best_i = np.empty(len(pts), dtype=np.int64)
        for k, p in enumerate(pts):
            best[k], best_i[k] = self._clearance_one(p)
        return best - self.r_robot, best_i

    def clearance(self, p: np.ndarray) -> tuple[float, int]:
        """(min distance from the robot ball's surface to any splat ellipsoid [m], splat index)."""
        c, i = self.clearance_batch(np.asarray(p, dtype=np.float64).reshape(1, 3))
        return float(c[0]), int(i[0])

    def in_contact(self, p: np.ndarray) -> bool:
        return self.clearance(p)[0] < 0.0

    def brute_force_clearance(self, p: np.ndarray, chunk: int = 1 << 18) -> tuple[float, int]:
        """Reference: every splat evaluated (in chunks of `chunk` splats)."""
        p = np.asarray(p, dtype=np.float64).reshape(3)
        best, best_i = math.inf, -1
        for s in range(0, self.n, chunk):
            sd = self.signed_distances(p, np.arange(s, min(self.n, s + chunk)))
            j = int(np.argmin(sd))
            if sd[j] < best:
                best, best_i = float(sd[j]), s + j
        return best - self.r_robot, best_i
