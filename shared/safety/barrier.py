"""The safety barrier h_s(p) = -(1/beta) log sum_i exp(-beta rho_i(p)) (paper eq. 13).

Two evaluators with one interface, `.evaluate(p) -> BarrierValue` and `.risk_min(points)`:

- `BruteForceBarrier`: every splat, float64 numpy (shared.safety.risk). The reference.
- `SafetyBarrier`: splats sorted into *size classes*, each with its own uniform grid, built
  once per map (shared.safety.spatial_index.SpatialIndex), and a *certified* cutoff, on the
  numba kernels of shared.safety.barrier_kernels. Both evaluators live in this module, side
  by side: the fast one is tested against the brute force.

Why size classes. rho_i(p) = |mu_i - p| - c_eps s_i(p) - r_v with
s_i(p) = sqrt(u^T Sigma_i u + sigma_i^2) <= s_max,i = sqrt(lambda_max(Sigma_i) + sigma_i^2), so

    rho_i(p) >= |mu_i - p| - kappa_i,     kappa_i = c_eps s_max,i + r_v.

Trained maps have heavy-tailed sizes (the donut x20: s_max median 5 cm, max 68 cm); one
global kappa from the largest splat would force every splat within R + 1.3 m to be
evaluated. Class k holds the splats whose largest scale is in a factor-2 bin (the geometry
alone decides the classes, so a pos_var update keeps them) and has its own
kappa_k = c_eps max_{i in k} s_max,i + r_v. For a cut-off level `cut` (in units of rho), the
evaluator computes rho_i of every splat of class k inside the ball |mu - p| < cut + kappa_k
(all of them enter S exactly, whatever their rho); every splat it does not evaluate has
rho_i >= cut. It also counts, from the grid's CSR starts alone (no splat touched), the n_box
splats in the cells within cut + delta2 + kappa_k (delta2 = ln N / beta); the N - n_box
beyond have rho_i >= cut + delta2. So the weight left out is

    T <= e^(-beta cut) [(n_box - n_eval) + (N - n_box) e^(-beta delta2)] <= e^(-beta cut) (n_box - n_eval + 1),

a *local* count: splats far away no longer raise the cut (before, T <= N_out e^(-beta cut)
with N_out ~ N: ln N / beta more cut, and more splats, the larger the map). Adding terms
only lowers h, so with S = sum_evaluated exp(-beta rho_i),

    h_E - T / (beta S) <= h_s <= h_E,     h_E = -(1/beta) log S.

`cut` is raised until T / (beta S) <= tol * max(|h_E|, h_floor) (tol = 1e-9 by default).

The gradient and Hessian sum the terms whose weight e_i / S is at least
(deriv_tol - T / S) / n_eval (all of them for deriv_tol = 0); the weight share left out,
delta = W / (S_d + W) (W: the left-out evaluated weight plus the bound T), is <= deriv_tol.
With G >= |grad rho_i| and H >= ||hess rho_i||_2 for every left-out term, and g', A', B' the
included terms' weighted mean gradient, Hessian and gradient outer product,

    |grad h_s - g'| <= e_g = delta (G + |g'|),
    ||hess h_s - hess'||_2 <= delta (H + ||A'||) + beta [delta (G^2 + tr B') + e_g (2 |g'| + e_g)],

and per term (m = |mu_i - p|, s = s_i(p), s_g,i the splat's largest scale)
|grad rho_i| <= 1 + c_eps s_g,i / m and ||hess rho_i||_2 <= 1/m + c_eps (2 s_g,i^2 / (m^2 s) +
4 s_g,i / m^2). A left-out term has m >= rho_drop + r_v + c_eps s_lo (rho_drop: the smallest
rho left out, or `cut` for the ones never evaluated; s_lo = sqrt(min scale^2 + min pos_var)
<= s_i for every splat and direction); with s >= s_lo and s_g,i <= max_i s_g,i these give G
and H. Both bounds are returned
(`grad_error_bound`, `hess_error_bound`) and tested against the float64 brute force
(tests/safety/test_barrier_surrounded.py); docs/design/maths.md derives them.

At a splat's centre (|mu_i - p|^2 < shared.safety.risk.CENTRE_B2) rho_i is
-c_eps sqrt(max_j Sigma_i,jj + sigma_i^2) - r_v, the infimum over the axis directions
(shared.safety.risk; >= -kappa_k, so the gather and the tail bound hold for it), in both
evaluators; the certificate above holds for h_s with that rho_i. Its term has no derivative: it
is left out of the gradient and Hessian sums, its weight counted in W with G = H = inf, so both
bounds are inf there (tests/safety/test_barrier_centre.py).

The trajectory cache (issue 31 item 2). Along a trajectory (and along the backup row's samples,
all within the stopping distance of p) the same splats are gathered again and again. The
evaluator keeps, per thread, the candidates of one ball: every splat of class k within
cut_c + kappa_k + delta of the point q where it was built, and n_box over the cells within
cut_c + delta2 + kappa_k + delta of q. A point p with |p - q| <= delta and a cut <= cut_c
evaluates the held candidates within cut + kappa_k of it and nothing else: every splat within
cut + kappa_k of p is held, and every splat within cut + delta2 + kappa_k of p is counted (a
larger local count: the tail bound above still holds, for a slightly larger cut). Any other
point, or a cut above cut_c, rebuilds it there (cut_c = cut + 2 delta + 1e-3: the warm start's
cut after a move of up to delta) when p is within 2 delta of the point evaluated before it (along a
trajectory; scattered points, a planner's path knots, take the plain gather and leave the cache
alone). `cache_delta` = 0 turns it off.

`risk_min` (exact min_i rho_i) uses the same classes: any splat of class k with
rho_i < r has |mu_i - p| < r + kappa_k, so scanning each class within best + kappa_k
(best = the smallest rho found so far) finds the exact minimum. It is batched over points
in one numba call.

The numba kernels (shared.safety.barrier_kernels) do not allocate: scratch buffers
(candidate indices and rho values) are kept per thread here and grown when a kernel reports
that it needs more room.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from typing import Any, cast

import numpy as np

from shared.maps.splatmap import SplatMap
from shared.safety.barrier_cache import C_BUILDS, C_DELTA, C_HITS, C_N, C_SIZE, C_VALID
from shared.safety.barrier_kernels import (
    RES_SIZE,
    _barrier_h_many,
    _barrier_kernel,
    _exact_min,
    _risk_min_batch,
)
from shared.safety.barrier_segments import SegmentQueries
from shared.safety.curvature import CurvatureCapsules
from shared.safety.level_table import fill_level_table
from shared.safety.lipschitz import front_of
from shared.safety.risk import at_centre, avar_coeff, log_sum_exp_min, splat_risk
from shared.safety.segment_kernels import _lower_values, _minima
from shared.safety.spatial_index import SpatialIndex

H_FLOOR = 1e-3  # [m] the relative tolerance is taken w.r.t. max(|h|, H_FLOOR)
HINT_RANGE = 0.1  # [m] a warm start is used for moves shorter than this
COLD_COUNT = 20_000  # the cold cut's guess of the splats near p (a guess only: the kernel raises a short cut)
DERIV_TOL = 1e-9  # the weight share the gradient and Hessian may leave out (their error is bounded)
CACHE_DELTA = 0.03  # [m] the trajectory cache serves the points within this of where it was built
_HESS_AT = np.array([[4, 5, 6], [5, 7, 8], [6, 8, 9]])  # the kernel's res entries of the Hessian
SAMPLE_ERR_PAD = 1e-6  # sample_tolerance's error scale is tol (1 + this): above the kernel's stop by its rounding


@dataclass(frozen=True)
class BarrierValue:
    h: float  # h_s(p) [m]
    grad: np.ndarray  # [3] grad_p h_s
    hess: np.ndarray  # [3, 3] hess_p h_s
    rho_min: float  # min_i rho_i(p) among the evaluated splats [m] (= the exact min when certified)
    n_evaluated: int  # splats whose rho was computed
    error_bound: float  # certified bound on |h - h_exact| [m] (0 for brute force)
    grad_error_bound: float = 0.0  # certified bound on |grad - grad h_exact| (0 for brute force)
    hess_error_bound: float = 0.0  # certified bound on ||hess - hess h_exact||_2 [1/m] (0 for brute force)
    n_derivs: int = 0  # terms summed in grad and hess (0: all, brute force)


class BruteForceBarrier:
    """h_s over all N splats, float64. O(N) per call: the reference for everything fast
    (`SafetyBarrier` below is tested against it)."""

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
        ctr = at_centre(p, self.means)
        if not ctr.any():
            h, g, H = log_sum_exp_min(rho, grad, hess, self.beta)
            return BarrierValue(h, g, H, float(rho.min()), self.n_splats, 0.0)
        # p at a splat's centre: h over every term (that one at its lower value), the derivatives over
        # the others (renormalised, as SafetyBarrier's kernel does); the centre's weight is left out, so
        # the derivatives' error is unbounded (no gradient exists there)
        h = log_sum_exp_min(rho, None, None, self.beta)[0]
        keep = ~ctr
        g, H = np.zeros(3), np.zeros((3, 3))
        if keep.any() and np.exp(-self.beta * (rho[keep] - rho.min())).sum() > 0.0:
            _, g, H = log_sum_exp_min(rho[keep], grad[keep], hess[keep], self.beta)
        return BarrierValue(h, g, H, float(rho.min()), self.n_splats, 0.0, math.inf, math.inf, int(keep.sum()))

    def h(self, p: np.ndarray) -> float:
        return log_sum_exp_min(self.rho(p), None, None, self.beta)[0]

    def h_many(self, points: np.ndarray) -> np.ndarray:  # points [K, 3] -> h_s [K]
        return np.array([self.h(p) for p in points], dtype=np.float64)

    def risk_min(self, points: np.ndarray) -> np.ndarray:
        return np.array([self.rho(p).min() for p in np.atleast_2d(points)])


class _Scratch(threading.local):
    def __init__(self, cache_delta: float) -> None:
        self.idx = np.empty(4096, np.int64)
        self.rho = np.empty(4096, np.float64)
        self.ew = np.empty(4096, np.float64)
        self.res = np.empty(RES_SIZE, np.float64)
        # the trajectory cache (shared.safety.barrier_cache): candidate rows, their kappa_k, state
        self.crows = np.empty(4096, np.int64)
        self.ckap = np.empty(4096, np.float64)
        self.cst = np.zeros(C_SIZE, np.float64)
        self.cst[C_DELTA] = cache_delta

    def grow(self, need: int, n_splats: int) -> None:
        size = min(max(need + need // 2, 2 * len(self.idx)), n_splats + 1)
        self.idx = np.empty(size, np.int64)
        self.rho = np.empty(size, np.float64)
        self.ew = np.empty(size, np.float64)
        # the cache's candidates move over (the retry then takes the path it would have taken)
        n_c = int(self.cst[C_N]) if self.cst[C_VALID] > 0.0 else 0
        crows, ckap = np.empty(max(size, n_c), np.int64), np.empty(max(size, n_c), np.float64)
        crows[:n_c], ckap[:n_c] = self.crows[:n_c], self.ckap[:n_c]
        self.crows, self.ckap = crows, ckap


def _value_of(r: np.ndarray) -> BarrierValue:  # r: _barrier_kernel's res [RES_SIZE]
    H = r[_HESS_AT]  # a new [3, 3] array (fancy indexing copies): ~2 us less than from nested lists
    return BarrierValue(float(r[0]), r[1:4].copy(), H, float(r[10]), int(r[11]), float(r[12]), float(r[16]),
                        float(r[17]), int(r[14]))


class SafetyBarrier(SegmentQueries):
    """Fast h_s with a certified truncation error (see the module docstring); its reference is
    `BruteForceBarrier` above. Along a segment (the backup row's samples): shared.safety.barrier_segments."""

    def __init__(self, splat_map: SplatMap | None, eps: float, beta: float, r_v: float, tol: float = 1e-9,
                 index: SpatialIndex | None = None, deriv_tol: float = DERIV_TOL,
                 cache_delta: float = CACHE_DELTA) -> None:
        if index is None and (splat_map is None or len(splat_map) == 0):
            raise ValueError("splat_map: the map has no splats")
        if not (beta > 0 and math.isfinite(beta)):
            raise ValueError(f"beta: expected a positive number, got {beta}")
        if not tol > 0:
            raise ValueError(f"tol: expected a positive tolerance, got {tol}")
        if not 0 <= deriv_tol < 1:
            raise ValueError(f"deriv_tol: expected a share in [0, 1), got {deriv_tol}")
        if not (0.0 <= cache_delta < math.inf):
            raise ValueError(f"cache_delta: expected a distance >= 0 [m] (0: no cache), got {cache_delta}")
        self.deriv_tol = float(deriv_tol)
        self.eps, self.beta, self.r_v, self.tol = float(eps), float(beta), float(r_v), float(tol)
        self.c = avar_coeff(eps)
        self.index = index if index is not None else SpatialIndex(cast(SplatMap, splat_map))  # not None: checked above
        self.kappa = float(self.index.kappas(self.c, self.r_v).max())  # the largest class's bound
        self._kap_min = float(self.index.kappas(self.c, self.r_v).min())
        self.n_splats = self.index.n_splats
        self._args = self.index.grid_args()
        # the local count's outer radius: the (N - n_box) splats beyond it weigh <= 1 splat at the cut
        self._delta2 = math.log(max(self.n_splats, 2)) / self.beta
        self._log_n_cold = math.log(min(self.n_splats, COLD_COUNT))
        self._scratch = _Scratch(float(cache_delta))
        # the warm start [5]: the last p, the cut it needed, whether there is one (as _barrier_h_many keeps it;
        # a thread that reads it half written gets a poorer first cut, which the kernel raises if too low)
        self._hint = np.zeros(5)
        # the backup row's looser samples keep their own warm start and trajectory cache (sample_h_many)
        self._sample_scratch = _Scratch(float(cache_delta))
        self._sample_hint = np.zeros(5)
        # and the robot's own point at that tolerance (robot_evaluate: the backup form's h_s at the robot)
        self._robot_scratch = _Scratch(float(cache_delta))
        self._robot_hint = np.zeros(5)
        # the backup row's curvature bound, kept for the segments of the next ticks (shared.safety.curvature)
        self._curvature = CurvatureCapsules(self.index, self.c, self.r_v, self.beta)

    @classmethod
    def from_index(cls, index: SpatialIndex, eps: float, beta: float, r_v: float, tol: float = 1e-9,
                   deriv_tol: float = DERIV_TOL, cache_delta: float = CACHE_DELTA) -> SafetyBarrier:
        """A barrier over an existing index (parameters change, the map does not)."""
        return cls(None, eps, beta, r_v, tol, index=index, deriv_tol=deriv_tol, cache_delta=cache_delta)

    @property
    def cache_stats(self) -> tuple[int, int]:
        """(rebuilds, hits) of this thread's trajectory cache."""
        cst = self._scratch.cst
        return int(cst[C_BUILDS]), int(cst[C_HITS])

    def _cold_cut(self, p: np.ndarray, tol: float | None = None, h_floor: float = H_FLOOR) -> float:
        """A first cut level: the exact min rho plus the margin for COLD_COUNT splats (the
        kernel raises it when the splats counted near p need more); tol None: the barrier's own."""
        ix = self.index
        rmin = _exact_min(p[0], p[1], p[2], 2.0 * ix.cell - self._kap_min, max(ix.cell, 0.05), self.c, self.r_v,
                          *self._args, ix.lo_all, ix.hi_all, self._kap_min)[0]
        tol_abs = (self.tol if tol is None else tol) * max(abs(rmin), h_floor)
        return rmin + (self._log_n_cold - math.log(tol_abs * self.beta)) / self.beta

    @property
    def warm_start(self) -> tuple[tuple[float, float, float], float] | None:
        """evaluate's warm start: (the last p, the cut it needed); None before the first evaluation (or after
        forget_warm_start), when the next one starts from the exact minimum."""
        h = self._hint.tolist()
        return ((h[0], h[1], h[2]), h[3]) if h[4] > 0.0 else None

    def forget_warm_start(self) -> None:
        """The next evaluate starts cold (from the exact minimum), as after a jump (tests, cold-start benchmarks)."""
        self._hint[:] = 0.0

    def evaluate(self, p: np.ndarray) -> BarrierValue:
        return self._warm_evaluate(np.asarray(p, dtype=np.float64), self._hint, self.tol, H_FLOOR, self._scratch)

    def sample_evaluate(self, p: np.ndarray, tol: float, h_floor: float) -> BarrierValue:
        """evaluate (h, grad, Hessian) at the samples' tolerance tol max(|h_E|, h_floor) (sample_tolerance's),
        with the samples' warm start and trajectory cache: the h_E of sample_h_many from the same state, bitwise
        (h_E - err <= h_s <= h_E). The backup row's segment end and minima need a gradient, not evaluate's
        1e-9: at 1e-4 / 0.1 m the cut is ~0.25 m shorter, ~1/4 of the splats near a surface (issue 31)."""
        return self._warm_evaluate(np.asarray(p, dtype=np.float64), self._sample_hint, tol, h_floor,
                                   self._sample_scratch)

    def robot_evaluate(self, p: np.ndarray, tol: float, h_floor: float) -> BarrierValue:
        """sample_evaluate at the robot's own position, with a warm start and trajectory cache of its own: the
        robot's track and its stopping segment's samples (d ahead of it) are two tracks, and one warm start
        for both would start each from the other's cut. The backup form's h_s at the robot
        (shared.safety.cbf.robot_value): its row takes the lower value h - error_bound, as it takes the
        samples' (issue 31: 2.5x fewer splats than evaluate's 1e-9 at indoor_500k's states)."""
        return self._warm_evaluate(np.asarray(p, dtype=np.float64), self._robot_hint, tol, h_floor,
                                   self._robot_scratch)

    def _warm_evaluate(self, p: np.ndarray, hint: np.ndarray, tol: float, h_floor: float,
                       sc: _Scratch) -> BarrierValue:
        """The kernel at p from the warm start `hint` [5] (read and written as _barrier_h_many does): along a
        trajectory the last cut plus twice the move is a good first guess; after a jump it would gather far
        too much, so start from the exact minimum instead."""
        p0, p1, p2 = float(p[0]), float(p[1]), float(p[2])
        dp = math.sqrt((p0 - hint[0]) ** 2 + (p1 - hint[1]) ** 2 + (p2 - hint[2]) ** 2) if hint[4] > 0.0 else math.inf
        cut = float(hint[3]) + 2.0 * dp + 1e-4 if dp < HINT_RANGE else self._cold_cut(p, tol, h_floor)
        r = self._run_kernel(p0, p1, p2, cut, tol, h_floor, sc)
        hint[0], hint[1], hint[2], hint[3], hint[4] = p0, p1, p2, r[13], 1.0
        return _value_of(r)

    def _run_kernel(self, p0: float, p1: float, p2: float, cut: float, tol: float, h_floor: float,
                    sc: _Scratch) -> np.ndarray:
        """_barrier_kernel at p from `cut`, with the derivatives, growing sc's buffers when it asks; its res."""
        ix = self.index
        while True:
            _barrier_kernel(p0, p1, p2, cut, self.beta, self.c, self.r_v, tol, h_floor, self.n_splats, self._delta2,
                            self.deriv_tol, ix.s_lo, ix.s_geo_max, *self._args, ix.lo_all, ix.hi_all, self._kap_min,
                            sc.idx, sc.rho, sc.ew, sc.res, sc.crows, sc.ckap, sc.cst)
            if sc.res[15] < 0:  # grow the scratch buffers and retry
                sc.grow(int(-sc.res[15]), self.n_splats)
                continue
            if sc.res[15] == 0:  # pragma: no cover
                raise RuntimeError("SafetyBarrier: the cutoff bound did not converge")
            return sc.res

    def h(self, p: np.ndarray) -> float:
        return self.evaluate(p).h

    def warm_up(self) -> float:
        """Compile, or load from numba's cache, every kernel of the per-state path (evaluate,
        h_many, risk_min) at the map's middle, and leave the warm-start hint as it was; the
        seconds it took. A service calls it before it announces: on a fresh checkout (no cache)
        the first call of a kernel compiles for seconds, longer than a stall rule waits (the
        backup row's h_many, first used near a surface, had a fleet's safety service killed).
        It also computes the map's gradient front (shared.safety.lipschitz.front_of, cached on the
        index), which the backup row's first step would otherwise pay: ~40 ms at 500K, and the
        rounds' table of its bound at every level (level_table.fill_level_table, ~8 ms at 500K)."""
        t0 = time.perf_counter()
        hint = self._hint.copy()
        ix = self.index
        p = 0.5 * (np.asarray(ix.lo_all, dtype=np.float64) + np.asarray(ix.hi_all, dtype=np.float64))
        self.evaluate(p)
        self.h_many(np.stack([p, p + 0.01]))
        self.risk_min(p[None, :])
        self.segment_gradient_bound(p, p + 0.01)
        self.segment_curvature(p, p + 0.01, 0.0)
        for g_skip in (None, 1.0):  # the row's rounds, and the shield's (segment_low)
            self._rounds(g_skip, p, np.array([1.0, 0.0, 0.0]), 0.5, 1.0, 1.0, (0.1, 0.002, 0.05, 0.5, 0.25), (8, 2, 4),
                         (0.3, 0.01, 30), lambda level: 1.0, np.full(1, np.nan), None)
        # the backup row's two small kernels on the samples (backup_segment): the first call of each
        # in a process loads it from numba's cache, 10-15 ms, on the first tick near a surface
        _lower_values(np.zeros(2), 1e-4, H_FLOOR)
        _minima(np.zeros(3), 0.05, 6)
        front_of(self)
        fill_level_table(self)  # the rounds' gradient bound at every level: no hand-back on a first visit
        self._hint[:] = hint
        return time.perf_counter() - t0

    def _h_many_args(self, tol: float | None = None, h_floor: float = H_FLOOR,
                     scratch: _Scratch | None = None) -> tuple[Any, ...]:
        """_barrier_h_many's arguments after `hint`: the warm start's range, the cold cut, the
        tolerances (the barrier's own, or the samples' tol and floor: sample_h_many), the grid, the
        scratch buffers as they are now (a grow replaces them; evaluate's, or the samples' own)."""
        ix = self.index
        sc = self._scratch if scratch is None else scratch
        return (HINT_RANGE, 2.0 * ix.cell - self._kap_min, max(ix.cell, 0.05), self._log_n_cold, self.beta, self.c,
                self.r_v, self.tol if tol is None else tol, h_floor, self.n_splats, self._delta2, *self._args,
                ix.lo_all, ix.hi_all, self._kap_min, sc.idx, sc.rho, sc.ew, sc.res, sc.crows, sc.ckap, sc.cst)

    def _run_h_many(self, pts: np.ndarray, out: np.ndarray, hint: np.ndarray, tol: float | None, h_floor: float,
                    scratch: _Scratch) -> None:
        done = 0
        while done < len(pts):
            done += _barrier_h_many(pts[done:], out[done:], hint, *self._h_many_args(tol, h_floor, scratch))
            if done < len(pts):
                if scratch.res[15] == 0:  # pragma: no cover
                    raise RuntimeError("SafetyBarrier: the cutoff bound did not converge")
                scratch.grow(int(-scratch.res[15]), self.n_splats)  # and go on from the point that needed it

    def h_many(self, points: np.ndarray) -> np.ndarray:
        """h_s at each of the points [K, 3] -> [K], in order: equal to [h(p) for p in points] (the
        same cuts, one after the other), in one numba call. The backup row's samples along the
        stopping segment: a per-point Python call cost the tick up to 16 x ~20 us."""
        pts = np.ascontiguousarray(np.atleast_2d(np.asarray(points, dtype=np.float64)))
        out = np.empty(len(pts))
        self._run_h_many(pts, out, self._hint, None, H_FLOOR, self._scratch)
        return out

    def sample_tolerance(self, tol: float, h_floor: float) -> tuple[float, float, float]:
        """The samples' tolerance (never finer than the barrier's own): (tol, floor, err_scale) with
        every value h_E of sample_h_many at them within h_E - err_scale max(|h_E|, floor) <= h_s <= h_E
        (err_scale = tol (1 + SAMPLE_ERR_PAD): the kernel stops once its tail bound is <= tol max(|h_E|,
        floor); the pad covers the rounding of that comparison; shared.safety.backup_segment)."""
        t, f = max(float(tol), self.tol), max(float(h_floor), H_FLOOR)
        return t, f, t * (1.0 + SAMPLE_ERR_PAD)

    def sample_h_many(self, points: np.ndarray, tol: float, h_floor: float) -> np.ndarray:
        """h_E at each of the points [K, 3] -> [K], as h_many but to the looser tolerance
        tol max(|h_E|, h_floor) (from sample_tolerance) and with the samples' own warm start and
        trajectory cache: evaluate's and h_many's are left as they were (a loose sample's cut would
        start evaluate's next cut too low, and the cache moved to the samples changes which splats
        evaluate sums). h_E >= h_s: the truncation only leaves positive terms out of the sum."""
        pts = np.ascontiguousarray(np.atleast_2d(np.asarray(points, dtype=np.float64)))
        out = np.empty(len(pts))
        self._run_h_many(pts, out, self._sample_hint, tol, h_floor, self._sample_scratch)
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
