"""The safety barrier h_s(p) = -(1/beta) log sum_i exp(-beta rho_i(p)) (paper eq. 13).

Two evaluators with one interface, `.evaluate(p) -> BarrierValue` and `.risk_min(points)`:

- `BruteForceBarrier`: every splat, float64 numpy (shared.safety.risk). The reference.
- `SafetyBarrier`: a uniform grid over the splat centres, built once per map, and a
  *certified* cutoff. Splats not evaluated all have |mu_i - p| >= R, hence
  rho_i >= R - kappa with kappa = c_eps * s_max + r_v (s_max bounds sqrt(lambda_max(Sigma_i)
  + sigma_i^2) over the gridded splats; the few very large splats are kept in a list that
  is always evaluated). Their total weight T <= N_far exp(-beta (R - kappa)), and since
  adding terms only lowers h,

      h_near - T / (beta S_near) <= h_s <= h_near.

  R is widened until T / (beta S_near) <= tol * max(|h_near|, h_floor). Splats inside the
  ball whose weight is below exp(-50) relative to the largest are counted into T too
  instead of getting a Hessian. The bound is on h; gradient and Hessian are checked
  against the brute force in the tests.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from shared.safety.risk import avar_coeff, covariance_upper, log_sum_exp_min, splat_risk
from shared.maps.splatmap import SplatMap

H_FLOOR = 1e-3  # [m] the relative tolerance is taken w.r.t. max(|h|, H_FLOOR)
_SKIP_EXPONENT = 50.0  # splats with beta (rho_i - rho_min) > this get no derivatives


@dataclass(frozen=True)
class BarrierValue:
    h: float  # h_s(p) [m]
    grad: np.ndarray  # [3] grad_p h_s
    hess: np.ndarray  # [3, 3] hess_p h_s
    rho_min: float  # min_i rho_i(p) among the evaluated splats [m] (= the exact min when certified)
    n_evaluated: int  # splats whose rho was computed
    error_bound: float  # certified bound on |h - h_exact| [m] (0 for brute force)


def _map_arrays(splat_map: SplatMap):
    means = splat_map.means.astype(np.float64)
    cov6 = covariance_upper(splat_map.covariances)
    var = np.zeros(len(splat_map)) if splat_map.pos_var is None else splat_map.pos_var.astype(np.float64)
    # sqrt(lambda_max(Sigma) + sigma^2): the largest std-dev of the distance along any direction
    s_max = np.sqrt(splat_map.scales.max(axis=1) ** 2 + var)
    return means, cov6, var, s_max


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
# numba kernels: one pass for rho over the candidate cells, one for derivatives


@numba.njit(cache=True, fastmath=False)
def _rho_one(p, mu, cov6, var, c, r_v):
    w0 = mu[0] - p[0]
    w1 = mu[1] - p[1]
    w2 = mu[2] - p[2]
    b = w0 * w0 + w1 * w1 + w2 * w2
    a = (cov6[0] * w0 * w0 + cov6[3] * w1 * w1 + cov6[5] * w2 * w2
         + 2.0 * (cov6[1] * w0 * w1 + cov6[2] * w0 * w2 + cov6[4] * w1 * w2))
    return math.sqrt(b) - c * math.sqrt(a / b + var) - r_v


@numba.njit(cache=True, fastmath=False)
def _accumulate_derivs(p, mu, cov6, var, c, wt, beta, G, A, B):
    """Add wt * grad rho to G, wt * hess rho to A, wt * grad grad^T to B (closed form, see shared.safety.risk)."""
    w = np.empty(3)
    w[0] = mu[0] - p[0]
    w[1] = mu[1] - p[1]
    w[2] = mu[2] - p[2]
    S = np.empty((3, 3))
    S[0, 0] = cov6[0]; S[0, 1] = cov6[1]; S[0, 2] = cov6[2]
    S[1, 0] = cov6[1]; S[1, 1] = cov6[3]; S[1, 2] = cov6[4]
    S[2, 0] = cov6[2]; S[2, 1] = cov6[4]; S[2, 2] = cov6[5]
    b = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
    m = math.sqrt(b)
    Sw = np.empty(3)
    for i in range(3):
        Sw[i] = S[i, 0] * w[0] + S[i, 1] * w[1] + S[i, 2] * w[2]
    q = (w[0] * Sw[0] + w[1] * Sw[1] + w[2] * Sw[2]) / b
    s2 = q + var
    s = math.sqrt(s2)
    gq = np.empty(3)
    g = np.empty(3)
    for i in range(3):
        gq[i] = 2.0 * (Sw[i] - q * w[i]) / b
        g[i] = -(w[i] / m - c * gq[i] / (2.0 * s))
    for i in range(3):
        G[i] += wt * g[i]
        for j in range(3):
            hq = 2.0 * ((S[i, j] - (q if i == j else 0.0)) - (w[i] * gq[j] + gq[i] * w[j])) / b
            hs = hq / (2.0 * s) - gq[i] * gq[j] / (4.0 * s2 * s)
            hm = ((1.0 if i == j else 0.0) - w[i] * w[j] / b) / m
            A[i, j] += wt * (hm - c * hs)
            B[i, j] += wt * g[i] * g[j]


@numba.njit(cache=True)
def _cell_range(p, R, lo, cell, dims):
    """Grid cells [i0, i1] (inclusive, per axis) of the cube around the ball B(p, R)."""
    i0 = np.empty(3, np.int64)
    i1 = np.empty(3, np.int64)
    for k in range(3):
        i0[k] = max(0, int(math.floor((p[k] - R - lo[k]) / cell)))
        i1[k] = min(dims[k] - 1, int(math.floor((p[k] + R - lo[k]) / cell)))
    return i0, i1


@numba.njit(cache=True)
def _barrier_kernel(p, R, beta, c, r_v, lo, cell, dims, cell_start, mu, cov6, var,
                    big_mu, big_cov6, big_var):
    """rho over the grid cells within R of p (splats with |mu - p| < R) and all big splats.

    Returns rho_min, log S' (S' = sum exp(-beta (rho - rho_min)) over the evaluated),
    grad, hess of h_near, number evaluated, number of gridded splats left out, and
    the log of the weight mass dropped inside the ball (relative to exp(-beta rho_min)).
    """
    n_grid = mu.shape[0]
    i0, i1 = _cell_range(p, R, lo, cell, dims)
    # pass 1: rho of every candidate
    cap = 0
    for ix in range(i0[0], i1[0] + 1):
        for iy in range(i0[1], i1[1] + 1):
            base = (ix * dims[1] + iy) * dims[2]
            if i1[2] >= i0[2]:
                cap += cell_start[base + i1[2] + 1] - cell_start[base + i0[2]]
    nb = big_mu.shape[0]
    idx = np.empty(cap + nb, np.int64)
    rho = np.empty(cap + nb)
    n = 0
    R2 = R * R
    for ix in range(i0[0], i1[0] + 1):
        for iy in range(i0[1], i1[1] + 1):
            base = (ix * dims[1] + iy) * dims[2]
            if i1[2] < i0[2]:
                continue
            for k in range(cell_start[base + i0[2]], cell_start[base + i1[2] + 1]):
                d0 = mu[k, 0] - p[0]
                d1 = mu[k, 1] - p[1]
                d2 = mu[k, 2] - p[2]
                if d0 * d0 + d1 * d1 + d2 * d2 < R2:
                    idx[n] = k
                    rho[n] = _rho_one(p, mu[k], cov6[k], var[k], c, r_v)
                    n += 1
    n_grid_in = n
    for k in range(nb):
        idx[n] = -1 - k
        rho[n] = _rho_one(p, big_mu[k], big_cov6[k], big_var[k], c, r_v)
        n += 1
    G = np.zeros(3)
    A = np.zeros((3, 3))
    B = np.zeros((3, 3))
    if n == 0:
        return np.inf, 0.0, G, A, 0, n_grid, -np.inf
    rmin = np.inf
    for t in range(n):
        if rho[t] < rmin:
            rmin = rho[t]
    # pass 2: weights and derivatives for splats that matter
    S = 0.0
    dropped = 0.0
    for t in range(n):
        x = beta * (rho[t] - rmin)
        if x > _SKIP_EXPONENT:
            dropped += math.exp(-x)
            continue
        e = math.exp(-x)
        S += e
        k = idx[t]
        if k >= 0:
            _accumulate_derivs(p, mu[k], cov6[k], var[k], c, e, beta, G, A, B)
        else:
            _accumulate_derivs(p, big_mu[-1 - k], big_cov6[-1 - k], big_var[-1 - k], c, e, beta, G, A, B)
    for i in range(3):
        G[i] /= S
    H = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            H[i, j] = A[i, j] / S - beta * (B[i, j] / S - G[i] * G[j])
    log_dropped = math.log(dropped) if dropped > 0 else -np.inf
    return rmin, math.log(S), G, H, n, n_grid - n_grid_in, log_dropped


@numba.njit(cache=True)
def _rho_min_kernel(p, R, c, r_v, lo, cell, dims, cell_start, mu, cov6, var, big_mu, big_cov6, big_var):
    i0, i1 = _cell_range(p, R, lo, cell, dims)
    rmin = np.inf
    R2 = R * R
    for ix in range(i0[0], i1[0] + 1):
        for iy in range(i0[1], i1[1] + 1):
            base = (ix * dims[1] + iy) * dims[2]
            if i1[2] < i0[2]:
                continue
            for k in range(cell_start[base + i0[2]], cell_start[base + i1[2] + 1]):
                d0 = mu[k, 0] - p[0]
                d1 = mu[k, 1] - p[1]
                d2 = mu[k, 2] - p[2]
                if d0 * d0 + d1 * d1 + d2 * d2 < R2:
                    r = _rho_one(p, mu[k], cov6[k], var[k], c, r_v)
                    if r < rmin:
                        rmin = r
    for k in range(big_mu.shape[0]):
        r = _rho_one(p, big_mu[k], big_cov6[k], big_var[k], c, r_v)
        if r < rmin:
            rmin = r
    return rmin


class SpatialIndex:
    """Splat data sorted into a uniform grid (CSR layout). Built once per map version.

    Splats whose largest std-dev exceeds `big_scale` are kept aside and always evaluated,
    so that one large floater does not inflate the cutoff bound kappa for every query.
    """

    def __init__(self, splat_map: SplatMap, cell_size: float | None = None, big_quantile: float = 0.995) -> None:
        means, cov6, var, s_max = _map_arrays(splat_map)
        n = len(means)
        lo, hi = means.min(axis=0), means.max(axis=0)
        extent = np.maximum(hi - lo, 1e-6)
        if cell_size is None:
            # about 2 splats per cell on average for a volume fill; surfaces make cells denser
            cell_size = float(max(extent.max() / 256.0, 2.0 * (np.prod(extent) / max(n, 1)) ** (1 / 3)))
        self.cell = float(cell_size)
        big_cut = float(np.quantile(s_max, big_quantile)) if n > 200 else np.inf
        big = s_max > max(big_cut, 0.5 * self.cell)
        self.n_big = int(big.sum())
        keep = ~big
        self.s_max_grid = float(s_max[keep].max()) if keep.any() else 0.0
        self.lo = lo - 1e-9
        self.dims = np.maximum(np.ceil(extent / self.cell).astype(np.int64) + 1, 1)
        ijk = np.clip(((means[keep] - self.lo) / self.cell).astype(np.int64), 0, self.dims - 1)
        flat = (ijk[:, 0] * self.dims[1] + ijk[:, 1]) * self.dims[2] + ijk[:, 2]
        order = np.argsort(flat, kind="stable")
        counts = np.bincount(flat, minlength=int(np.prod(self.dims)))
        self.cell_start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        keep_idx = np.flatnonzero(keep)[order]
        self.mu = np.ascontiguousarray(means[keep_idx])
        self.cov6 = np.ascontiguousarray(cov6[keep_idx])
        self.var = np.ascontiguousarray(var[keep_idx])
        self.big_mu = np.ascontiguousarray(means[big])
        self.big_cov6 = np.ascontiguousarray(cov6[big])
        self.big_var = np.ascontiguousarray(var[big])
        self.n_grid = len(keep_idx)
        self.n_splats = n
        self.diameter = float(np.linalg.norm(extent))

    def grid_args(self):
        return (self.lo, self.cell, self.dims, self.cell_start, self.mu, self.cov6, self.var,
                self.big_mu, self.big_cov6, self.big_var)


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
        self.index = index if index is not None else SpatialIndex(splat_map)
        self.kappa = self.c * self.index.s_max_grid + self.r_v  # rho_i >= |mu_i - p| - kappa (gridded)
        self.n_splats = self.index.n_splats
        self._hint: tuple[np.ndarray, float] | None = None  # (last p, radius it needed)

    @classmethod
    def from_index(cls, index: SpatialIndex, eps: float, beta: float, r_v: float, tol: float = 1e-9) -> "SafetyBarrier":
        """A barrier over an existing index (parameters change, the map does not)."""
        return cls(None, eps, beta, r_v, tol, index=index)

    def _needed_radius(self, rho_min: float, log_s: float, h_near: float, n_far: int) -> float:
        # smallest R with n_far exp(-beta (R - kappa)) <= tol_abs * beta * exp(-beta rho_min) S'
        tol_abs = self.tol * max(abs(h_near), H_FLOOR)
        return self.kappa + rho_min + (math.log(max(n_far, 1)) - math.log(tol_abs * self.beta) - log_s) / self.beta

    def evaluate(self, p: np.ndarray) -> BarrierValue:
        p = np.ascontiguousarray(p, dtype=np.float64)
        if self._hint is not None:
            R = self._hint[1] + 2.0 * float(np.linalg.norm(p - self._hint[0])) + 1e-3
        else:
            R = 4.0 * self.index.cell + self.kappa
        args = self.index.grid_args()
        for _ in range(60):
            rmin, log_s, g, H, n_eval, n_far, log_drop = _barrier_kernel(
                p, R, self.beta, self.c, self.r_v, *args)
            if not math.isfinite(rmin):
                R *= 2.0
                continue
            h_near = rmin - log_s / self.beta
            # log of T / (beta S_near): far splats plus the ones dropped inside the ball
            log_far = (math.log(n_far) - self.beta * (R - self.kappa) + self.beta * rmin) if n_far else -math.inf
            log_t = np.logaddexp(log_far, log_drop)
            log_bound = log_t - log_s - math.log(self.beta)
            bound = math.exp(log_bound) if log_bound > -700 else 0.0
            R_need = self._needed_radius(rmin, log_s, h_near, n_far)
            if bound <= self.tol * max(abs(h_near), H_FLOOR) or n_far == 0:
                self._hint = (p.copy(), max(R_need, 0.0))
                return BarrierValue(h_near, g, H, rmin, n_eval, bound)
            R = max(R_need * 1.02 + 1e-6, R * 1.1)
        raise RuntimeError("SafetyBarrier: the cutoff bound did not converge")  # pragma: no cover

    def h(self, p: np.ndarray) -> float:
        return self.evaluate(p).h

    def risk_min(self, points: np.ndarray) -> np.ndarray:
        """Exact min_i rho_i per point [K, 3] -> [K] (r_min of the paper's risk mask)."""
        pts = np.atleast_2d(np.asarray(points, dtype=np.float64))
        out = np.empty(len(pts))
        args = self.index.grid_args()
        for k, p in enumerate(pts):
            R = 4.0 * self.index.cell + self.kappa
            while True:
                rmin = _rho_min_kernel(np.ascontiguousarray(p), R, self.c, self.r_v, *args)
                # any splat outside the ball has rho >= R - kappa
                if rmin <= R - self.kappa or R > float(np.linalg.norm(p - self.index.lo)) + self.index.diameter:
                    out[k] = rmin
                    break
                R = max(2.0 * R, rmin + self.kappa + 1e-6) if math.isfinite(rmin) else 2.0 * R
        return out
