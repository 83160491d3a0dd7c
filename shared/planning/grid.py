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
from dataclasses import dataclass

import numba
import numpy as np
from scipy import ndimage

from shared.maps.splatmap import SplatMap
from shared.safety.risk import avar_coeff, covariance_upper


@numba.njit(cache=True)
def _accumulate(S, lo, res, dims, mu, cov6, var, smax, c, r_v, beta, h_cut):  # type: ignore[no-untyped-def]
    """S[v] += exp(-beta rho_i(x_v)) for every splat i and voxel v within its cut-off ball."""
    nx, ny, nz = dims[0], dims[1], dims[2]
    for i in range(mu.shape[0]):
        R = c * smax[i] + r_v + h_cut
        i0 = max(int(math.floor((mu[i, 0] - R - lo[0]) / res)), 0)
        i1 = min(int(math.ceil((mu[i, 0] + R - lo[0]) / res)), nx - 1)
        j0 = max(int(math.floor((mu[i, 1] - R - lo[1]) / res)), 0)
        j1 = min(int(math.ceil((mu[i, 1] + R - lo[1]) / res)), ny - 1)
        k0 = max(int(math.floor((mu[i, 2] - R - lo[2]) / res)), 0)
        k1 = min(int(math.ceil((mu[i, 2] + R - lo[2]) / res)), nz - 1)
        if i0 > i1 or j0 > j1 or k0 > k1:
            continue
        R2 = R * R
        for a in range(i0, i1 + 1):
            w0 = mu[i, 0] - (lo[0] + a * res)
            for b in range(j0, j1 + 1):
                w1 = mu[i, 1] - (lo[1] + b * res)
                d01 = w0 * w0 + w1 * w1
                if d01 > R2:
                    continue
                for k in range(k0, k1 + 1):
                    w2 = mu[i, 2] - (lo[2] + k * res)
                    bb = d01 + w2 * w2
                    if bb > R2:
                        continue
                    if bb < 1e-24:
                        bb = 1e-24
                    q = (cov6[i, 0] * w0 * w0 + cov6[i, 3] * w1 * w1 + cov6[i, 5] * w2 * w2
                         + 2.0 * (cov6[i, 1] * w0 * w1 + cov6[i, 2] * w0 * w2 + cov6[i, 4] * w1 * w2)) / bb
                    rho = math.sqrt(bb) - c * math.sqrt(q + var[i]) - r_v
                    if rho < h_cut:
                        S[a, b, k] += math.exp(-beta * (rho - h_cut))


@dataclass
class RiskGrid:
    """h on the voxel centres lo + res * (i, j, k); free = h >= h_free."""

    lo: np.ndarray  # [3] centre of voxel (0, 0, 0) [m]
    res: float  # voxel edge [m]
    h: np.ndarray  # [nx, ny, nz] soft-min risk at the centres, saturated at h_cut [m]
    h_free: float  # threshold of a free voxel [m]
    h_cut: float  # saturation value (no splat within reach) [m]
    build_ms: float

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
        return self.lo + np.asarray(ijk, dtype=np.float64) * self.res

    def sample(self, points: np.ndarray) -> np.ndarray:
        """Trilinear h at points [K, 3] (outside the grid: h_cut)."""
        pts = (np.atleast_2d(points) - self.lo) / self.res
        return np.asarray(ndimage.map_coordinates(self.h, pts.T, order=1, mode="constant", cval=self.h_cut))

    def clearance(self) -> np.ndarray:
        """Distance [m] from each free voxel centre to the nearest blocked one (0 when blocked)."""
        free = self.free
        if free.all():
            return np.full(free.shape, np.inf)
        return np.asarray(ndimage.distance_transform_edt(free)) * self.res


def build_risk_grid(splat_map: SplatMap, eps: float, beta: float, r_v: float, lo: np.ndarray,
                    hi: np.ndarray, res: float, h_free: float, h_cut: float | None = None) -> RiskGrid:
    """The risk grid over the box [lo, hi] (corners [3]) at voxel edge `res` [m].

    Splats whose cut-off ball misses the box are skipped; `h_cut` (default h_free + 4/beta + res)
    is where the grid saturates: values below it are the soft-min of every splat that matters.
    """
    import time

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
    means = splat_map.means.astype(np.float64)
    var = np.zeros(len(means)) if splat_map.pos_var is None else splat_map.pos_var.astype(np.float64)
    smax = np.sqrt(splat_map.scales.max(axis=1) ** 2 + var)
    reach = c * smax + r_v + h_cut
    near = np.all((means >= lo - reach[:, None]) & (means <= hi + reach[:, None]), axis=1)
    cov6 = covariance_upper(splat_map.covariances[near])
    S = np.zeros(tuple(int(d) for d in dims))
    _accumulate(S, lo, float(res), dims, np.ascontiguousarray(means[near]), np.ascontiguousarray(cov6),
                np.ascontiguousarray(var[near]), np.ascontiguousarray(smax[near]), c, float(r_v), float(beta), h_cut)
    # h = h_cut - log(1 + S') / beta: S' holds exp(-beta (rho - h_cut)) for rho < h_cut; the 1
    # stands in for the saturated remainder, so h <= h_cut everywhere and h -> soft-min below it
    h = h_cut - np.log1p(S) / beta
    return RiskGrid(lo, float(res), h, float(h_free), h_cut, (time.perf_counter() - t0) * 1e3)
