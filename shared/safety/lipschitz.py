"""A bound on |grad h_s| from the splats' own covariances, valid wherever h_s >= a level.

The backup row's certificate (shared.safety.backup_segment) and the planner's check between its
samples (shared.planning.path) need a Lipschitz constant of h_s along a line. With
h_s = -(1/beta) log sum_i exp(-beta rho_i), grad h_s = sum_i w_i grad rho_i is a convex
combination (w = softmax(-beta rho)), so |grad h_s| <= max_i |grad rho_i|. For one splat
(shared.safety.risk: m = |mu - p|, u = (mu - p)/m, s^2 = u^T Sigma u + sigma^2 = Q),

    grad_p rho = -u + c (I - u u^T) Sigma u / (m s),

two orthogonal parts, so |grad rho|^2 = 1 + t^2 with t = c |(I - u u^T) Sigma u| / (m s).
By Bhatia-Davis, |(I - u u^T) Sigma u|^2 = Var_u(lambda) <= (A - Q)(Q - B), where
A = lambda_max + sigma^2, B = lambda_min + sigma^2 and Q in [B, A]. Where h_s >= lam,
every rho_i >= h_s >= lam (h_s <= min rho), so m = rho + c s + r_v >= lam + r_v + c sqrt(Q).
With d = lam + r_v, maximising over Q gives two bounds, both rigorous:

    t <= c (sqrt A - sqrt B) / (d + c sqrt B)          (d + c sqrt B > 0)
    t <= (A - B) / (2 sqrt(A B))                       (d >= 0: m >= c s)

and G(lam) = max_i sqrt(1 + min(t1_i, t2_i)^2) bounds |grad h_s| on {h_s >= lam}. min(t1, t2)
grows with A and falls with B, so the maximum over the map is reached on the Pareto front of
(largest A, smallest B): computed once per splat geometry and variance (`GradientFront`, cached
on the barrier's index), then G(lam) for any level costs microseconds.

A Lipschitz bound valid only on {h >= lam} still certifies an interval: if h < lam somewhere on
[a, b], the first and last crossings of lam lie within it and h >= lam outside them, so
h(a) - lam + h(b) - lam <= G (b - a); hence (h(a) + h(b) - G (b - a)) / 2 >= lam proves
h >= lam on [a, b]. lambda_max = s_geo^2 (the largest scale; closed form without the index), and
lambda_min is the smaller root of z^2 - (trace - lambda_max) z + det / lambda_max, less a round-off
margin, so no eigen-decomposition is needed. The map's h_s itself
is approximate within the barrier's error bound (1e-9 relative): the callers' tolerances cover it.

G is infinite where no bound exists (d + c sqrt B <= 0, or d < 0 with B = 0): the callers then
certify nothing and brake (never fail open).
"""

from __future__ import annotations

import math
import threading
import weakref
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from shared.safety.lipschitz_kernels import _front_levels, _front_levels_geo, _front_update, _lam_min_rows
from shared.safety.risk import avar_coeff, covariance_upper


@dataclass
class GradientFront:
    """The Pareto front of the splats' (sqrt A, sqrt B): largest sqrt A for each smallest sqrt B."""
    sqrt_a: np.ndarray  # [F] increasing
    sqrt_b: np.ndarray  # [F] non-decreasing (a splat with larger B and no larger A is dominated)
    n_splats: int
    _cache: dict[tuple[float, float, float], float] = field(default_factory=dict)

    def bound(self, c: float, r_v: float, level: float) -> float:
        """G(level) = max_i |grad rho_i| on {h_s >= level} (module docstring); inf where unbounded."""
        key = (c, r_v, level)
        got = self._cache.get(key)
        if got is not None:
            return got
        d = level + r_v
        sa, sb = self.sqrt_a, self.sqrt_b
        den1 = d + c * sb
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = np.where(den1 > 0.0, c * (sa - sb) / np.where(den1 > 0.0, den1, 1.0), np.inf)
            t2 = np.where(sb > 0.0, (sa * sa - sb * sb) / (2.0 * sa * np.where(sb > 0.0, sb, 1.0)), np.inf)
        t = np.minimum(t1, t2) if d >= 0.0 else t1
        out = float(np.sqrt(1.0 + float(np.max(t)) ** 2)) if np.all(np.isfinite(t)) else math.inf
        if len(self._cache) < 256:
            self._cache[key] = out
        return out


LEVELS = 4096  # sqrt(B) is rounded down onto this many log-spaced levels (a factor 1.006 apart)
SQRT_B_LO, SQRT_B_HI = 1e-7, 1e2  # [m] below the lowest level: 0


def gradient_front(cov6: np.ndarray, var: np.ndarray,  # cov6 [N, 6] (xx xy xz yy yz zz), var [N]
                   lam_max: np.ndarray | None = None) -> GradientFront:  # [N] lambda_max, when known
    """The front of a map's splats from their covariances' upper triangles and pos_var. sqrt(B)
    is rounded down onto LEVELS log levels (smaller B only raises the bound: still rigorous), and
    each level keeps its largest A: O(N), no sort (2M splats in a fraction of a second)."""
    if lam_max is None:
        lam_max = _lambda_max(*(cov6[:, k] for k in range(6)))
    step, best_a, min_b, count = _front_arrays()
    # per splat: lambda_min as the smaller root of z^2 - (tr - lambda_max) z + det / lambda_max (the
    # stable form), less the determinant's round-off (<~ 1e-14 lambda_max^3, over lambda_max (tr -
    # lambda_max)): a lower bound; then sqrt A, sqrt B (one numba pass: lipschitz_kernels),
    # and each row's level (0: below SQRT_B_LO), each level's largest A and smallest B
    _front_levels(cov6, np.ascontiguousarray(var, dtype=np.float64), np.ascontiguousarray(lam_max, dtype=np.float64),
                  SQRT_B_LO, step, best_a, min_b, count)
    return _front_of_levels(step, best_a, min_b, count, len(cov6))


def _front_arrays() -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """The levels' step and their empty (largest sqrt A, smallest sqrt B, count)."""
    step = math.log(SQRT_B_HI / SQRT_B_LO) / (LEVELS - 1)
    return step, np.full(LEVELS + 1, -np.inf), np.full(LEVELS + 1, np.inf), np.zeros(LEVELS + 1, np.int64)


def _front_of_levels(step: float, best_a: np.ndarray, min_b: np.ndarray,  # [LEVELS + 1] each
                     count: np.ndarray, n: int) -> GradientFront:
    """The front from each level's largest sqrt A and smallest sqrt B (levels without rows left out)."""
    level_b = np.concatenate([[0.0], SQRT_B_LO * np.exp(step * np.arange(LEVELS))])  # [LEVELS + 1]
    present = np.flatnonzero(count)
    best_a = best_a[present]
    lb = np.minimum(level_b[present], min_b[present])
    run = np.maximum.accumulate(best_a)  # a level dominated by a lower one (no smaller A) drops out
    keep = np.ones(len(best_a), dtype=bool)
    keep[1:] = run[1:] > run[:-1]
    return GradientFront(np.ascontiguousarray(best_a[keep] * (1.0 + 1e-12)), np.ascontiguousarray(lb[keep]), n)


class _Geometry:
    """An index structure's lambda_min per row (geometry only), and its front's levels for the pos_var
    it was last computed with (each row's level, each level's largest sqrt A, smallest sqrt B, count)."""

    def __init__(self, lam_min: np.ndarray) -> None:  # [N]
        self.lam_min = lam_min
        self.lock = threading.Lock()
        self.var: np.ndarray | None = None  # [N] the pos_var the levels are for
        self.level = np.zeros(len(lam_min), np.int16)
        _, self.best_a, self.min_b, self.count = _front_arrays()


# keyed by id of the structure's `data` array (shared by every with_pos_var of it; the entry goes with the
# array): a pos_var update's front then costs the changed rows (and the levels they may have led), not the
# eigenvalue bounds of every row
_GEOMETRY: dict[int, tuple[weakref.ref[np.ndarray], _Geometry]] = {}
UPDATE_FRACTION = 0.125  # more changed rows than this share of the map: a full pass


def _geometry(data: np.ndarray, s_geo: np.ndarray) -> _Geometry:
    key = id(data)
    got = _GEOMETRY.get(key)
    if got is not None and got[0]() is data:
        return got[1]
    lam_min = np.empty(len(data))
    _lam_min_rows(data[:, 3:9], np.ascontiguousarray(s_geo, dtype=np.float64), lam_min)
    geo = _Geometry(lam_min)
    _GEOMETRY[key] = (weakref.ref(data), geo)
    weakref.finalize(data, _GEOMETRY.pop, key, None)
    return geo


def geometry_lam_min(data: np.ndarray, s_geo: np.ndarray) -> np.ndarray:  # data [N, >=9], s_geo [N] -> [N]
    """lambda_min (a lower bound) of each row of an index's `data` (Sigma's upper triangle in columns
    3..8), lambda_max = (s_geo (1 + 1e-9))^2; computed once per structure and kept while `data` lives."""
    return _geometry(data, s_geo).lam_min


def index_front(data: np.ndarray, s_geo: np.ndarray, var: np.ndarray) -> GradientFront:  # [N, >=9], [N], [N]
    """gradient_front(data[:, 3:9], var, (s_geo (1 + 1e-9))^2), the same numbers, from the structure's
    kept lambda_min and levels: a pass of sqrt and log per row the first time, then (another pos_var of
    the same structure) the changed rows and the levels they may have led (lipschitz_kernels._front_update)."""
    geo = _geometry(data, s_geo)
    sg = np.ascontiguousarray(s_geo, dtype=np.float64)
    v = np.ascontiguousarray(var, dtype=np.float64)
    step = math.log(SQRT_B_HI / SQRT_B_LO) / (LEVELS - 1)
    with geo.lock:
        rows = None if geo.var is None else np.flatnonzero(geo.var != v)
        if rows is not None and geo.var is not None and len(rows) <= UPDATE_FRACTION * len(v):
            if len(rows):
                _front_update(sg, geo.lam_min, geo.var, v, rows.astype(np.int64), geo.level, SQRT_B_LO, step,
                              geo.best_a, geo.min_b, geo.count)
                geo.var[rows] = v[rows]
        else:
            _, geo.best_a, geo.min_b, geo.count = _front_arrays()
            _front_levels_geo(sg, geo.lam_min, v, SQRT_B_LO, step, geo.best_a, geo.min_b, geo.count, geo.level)
            geo.var = v.copy()
        return _front_of_levels(step, geo.best_a, geo.min_b, geo.count, len(data))


def _lambda_max(xx: np.ndarray, xy: np.ndarray, xz: np.ndarray, yy: np.ndarray, yz: np.ndarray,
                zz: np.ndarray) -> np.ndarray:
    """The largest eigenvalue of each symmetric 3x3 (closed form, trigonometric), rounded up by a hair."""
    q = (xx + yy + zz) / 3.0
    p1 = xy * xy + xz * xz + yz * yz
    p2 = (xx - q) ** 2 + (yy - q) ** 2 + (zz - q) ** 2 + 2.0 * p1
    p = np.sqrt(p2 / 6.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        ip = np.where(p > 0.0, 1.0 / p, 0.0)
    b00, b11, b22 = (xx - q) * ip, (yy - q) * ip, (zz - q) * ip
    b01, b02, b12 = xy * ip, xz * ip, yz * ip
    r = 0.5 * (b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02))
    phi = np.arccos(np.clip(r, -1.0, 1.0)) / 3.0
    lam: np.ndarray = (q + 2.0 * p * np.cos(phi)) * (1.0 + 1e-9) + 1e-18
    return lam


_FRONTS: weakref.WeakKeyDictionary[Any, GradientFront] = weakref.WeakKeyDictionary()


def front_of(barrier: Any) -> GradientFront | None:
    """The gradient front of a barrier's map (cached on its index, or on the barrier itself), or
    None when the barrier does not expose its splats (then no bound: the callers brake)."""
    index = getattr(barrier, "index", None)
    key = index if index is not None else barrier
    try:
        got = _FRONTS.get(key)
    except TypeError:  # not weak-referenceable
        return None
    if got is not None:
        return got
    if index is not None and hasattr(index, "data") and hasattr(index, "var"):
        s_geo = getattr(index, "s_geo_rows", None)  # the largest scale: lambda_max = s_geo^2 exactly
        data = index.data
        if s_geo is not None and isinstance(data, np.ndarray) and data.dtype == np.float64 and data.ndim == 2:
            front = index_front(data, s_geo, index.var)  # (lambda_min kept per structure)
        else:
            lam_max = None if s_geo is None else (np.asarray(s_geo, dtype=np.float64) * (1.0 + 1e-9)) ** 2
            front = gradient_front(np.asarray(data[:, 3:9], dtype=np.float64),
                                   np.asarray(index.var, dtype=np.float64), lam_max)
    elif hasattr(barrier, "covs") and hasattr(barrier, "means"):
        cov6 = covariance_upper(barrier.covs)
        pv = getattr(barrier, "pos_var", None)
        front = gradient_front(cov6, np.zeros(len(cov6)) if pv is None else np.asarray(pv, dtype=np.float64))
    else:
        return None
    _FRONTS[key] = front
    return front


def gradient_bound(barrier: Any, level: float) -> float:
    """G(level): a bound on |grad h_s| wherever h_s >= level, for this barrier's map, eps and r_v
    (module docstring); inf when none can be given."""
    front = front_of(barrier)
    c = getattr(barrier, "c", None)
    if c is None:
        eps = getattr(barrier, "eps", None)
        c = avar_coeff(float(eps)) if eps is not None else None
    r_v = getattr(barrier, "r_v", None)
    if front is None or c is None or r_v is None or not math.isfinite(level):
        return math.inf
    return front.bound(float(c), float(r_v), float(level))


LEVEL_STEP = 0.01  # [m] levels are rounded down to this grid (G grows as the level falls: still a bound)
LEVEL_TOP = 0.3  # [m] levels above this use this one (its G is near the far-field 1)


def lipschitz_of(barrier: Any) -> Callable[[float], float]:
    """level -> G(level rounded down to LEVEL_STEP, at most LEVEL_TOP): the bound the backup
    certificate and the planner use (a few dozen levels at most, each cached on the front).

    One function per barrier (cached while it lives), which keeps the levels it was asked for: a
    barrier's front (front_of: per index, for the index's lifetime), c and r_v are fixed when it is
    made, so G at a level is too; ~3 us a call through gradient_bound, ~0.1 us from the memo (the
    filter step asks 3-5 times: h_margin, h_margin + skip, the samples' targets)."""
    try:
        got = _LIPS.get(barrier)
    except TypeError:  # not weak-referenceable: no cache
        return _level_bound(lambda: barrier)
    if got is None:  # the cached one holds the barrier weakly (a strong reference would keep it alive)
        got = _LIPS[barrier] = _level_bound(weakref.ref(barrier))
    return got


_LIPS: weakref.WeakKeyDictionary[Any, Callable[[float], float]] = weakref.WeakKeyDictionary()
LIP_MEMO = 4096  # levels kept per barrier (a tick's targets are continuous: beyond this, computed)


def _level_bound(barrier_of: Callable[[], Any]) -> Callable[[float], float]:
    memo: dict[float, float] = {}

    def lip(level: float) -> float:
        got = memo.get(level)
        if got is not None:
            return got
        if not math.isfinite(level):
            return math.inf
        q = math.floor(min(level, LEVEL_TOP) / LEVEL_STEP + 1e-9) * LEVEL_STEP
        barrier = barrier_of()
        if barrier is None:  # gone: no bound (the callers brake)
            return math.inf
        out = gradient_bound(barrier, round(q, 6))
        if len(memo) < LIP_MEMO:
            memo[level] = out
        return out
    return lip


@dataclass(frozen=True)
class PathCertificate:
    """What `certify_path` proved of h_s along a polyline between its samples."""
    bad: np.ndarray  # [K-1] bool: intervals not proved >= level (a sample below it, or no bound)
    lower_bound: float  # min over the proved intervals of their certified lower bound [m] (inf if none)
    n_new: int  # barrier evaluations added between the samples
    lip: float  # G(level) used


def certify_path(barrier: Any, pts: np.ndarray, hs: np.ndarray, level: float,  # pts [K, 3], hs [K]
                 lip: Callable[[float], float] | None = None, max_new: int = 50_000, rounds: int = 6,
                 max_pieces: int = 64) -> PathCertificate:
    """Prove h_s >= level on every straight piece between consecutive samples of a path (the
    planner's exact check between its samples): an interval of length w with end values h_a, h_b
    is proved when (h_a + h_b - G w)/2 >= level (G = lip(level), module docstring); else it is split
    into ceil(G w / (2 (min(h_a, h_b) - level))) pieces, evaluated in one h_many call per round."""
    lip = lip if lip is not None else lipschitz_of(barrier)
    g = lip(level)
    k = len(pts)
    bad = np.zeros(max(k - 1, 0), dtype=bool)
    if k < 2:
        return PathCertificate(bad, math.inf, 0, g)
    if not math.isfinite(g):
        return PathCertificate(np.ones(k - 1, dtype=bool), math.inf, 0, g)
    a, b = pts[:-1], pts[1:]
    ha, hb = hs[:-1], hs[1:]
    owner = np.arange(k - 1)  # the path interval each piece belongs to
    lowest = math.inf
    n_new = 0
    for r in range(rounds + 1):
        w = np.linalg.norm(b - a, axis=1)
        lb = 0.5 * (ha + hb - g * w)
        ok = lb >= level
        if ok.any():
            lowest = min(lowest, float(lb[ok].min()))
        low_end = np.minimum(ha, hb)
        hopeless = ~ok & (low_end <= level)
        bad[owner[hopeless]] = True
        split = ~ok & ~hopeless & ~bad[owner]
        if not split.any():
            return PathCertificate(bad, lowest, n_new, g)
        n = np.clip(np.ceil(g * w[split] / (2.0 * (low_end[split] - level))), 2, max_pieces).astype(np.int64)
        if r == rounds or n_new + int((n - 1).sum()) > max_new:
            bad[owner[split]] = True  # rounds or budget exhausted: what is left is not proved
            break
        sa, sb, sha, shb, so = a[split], b[split], ha[split], hb[split], owner[split]
        t = np.concatenate([np.arange(nn + 1) / nn for nn in n])  # each piece's knots, ends included
        rep = np.repeat(np.arange(len(n)), n + 1)
        knots = sa[rep] + t[:, None] * (sb - sa)[rep]
        inner = (t > 0.0) & (t < 1.0)
        hk = np.empty(len(t))
        hk[t == 0.0] = sha
        hk[t == 1.0] = shb
        hk[inner] = barrier.h_many(knots[inner])
        n_new += int(inner.sum())
        last = np.cumsum(n + 1) - 1  # each split interval's last knot: no piece starts there
        start = np.ones(len(t), dtype=bool)
        start[last] = False
        idx = np.flatnonzero(start)
        a, b, ha, hb, owner = knots[idx], knots[idx + 1], hk[idx], hk[idx + 1], so[rep[idx]]
    return PathCertificate(bad, lowest, n_new, g)
