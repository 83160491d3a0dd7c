"""The per-splat pass of shared.safety.lipschitz.gradient_front in one numba loop.

`_sqrt_ab` gives sqrt A = sqrt(lambda_max + sigma^2) and sqrt B = sqrt(lambda_min + sigma^2) of
one splat, lambda_min the smaller root of z^2 - (tr - lambda_max) z + det / lambda_max less its
round-off margin (lipschitz's docstring): the numpy expressions it replaced, term for term and in
their order (the same numbers, tests/safety/test_lipschitz_kernels.py). `_front_levels` takes
every row's level and keeps each level's largest sqrt A and smallest sqrt B in the same loop,
without the ~30 temporary [N] arrays of the numpy pass (6M splats: ~0.1 s).
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True, nogil=True, inline="always")
def _lam_min(xx: float, xy: float, xz: float, yy: float, yz: float, zz: float, lm: float) -> float:
    """lambda_min (a lower bound) of the covariance (xx xy xz yy yz zz) with lambda_max lm: geometry only."""
    tr = xx + yy + zz
    det = xx * (yy * zz - yz * yz) - xy * (xy * zz - yz * xz) + xz * (xy * yz - yy * xz)
    rest = max(tr - lm, 0.0)  # lambda_min + lambda_mid
    prod = max(det, 0.0) / lm if lm > 0.0 else 0.0  # lambda_min lambda_mid
    root = math.sqrt(max(rest * rest - 4.0 * prod, 0.0))
    lam_min = 2.0 * prod / (rest + root) if rest > 0.0 else 0.0
    round_off = 1e-14 * lm * lm / rest if rest > 0.0 else 0.0
    lam_min = lam_min * (1.0 - 1e-9) - round_off
    return min(max(lam_min, 0.0), lm)


@numba.njit(cache=True, nogil=True, inline="always")
def _sqrt_ab(xx: float, xy: float, xz: float, yy: float, yz: float, zz: float, lm: float,
             v: float) -> tuple[float, float]:
    """(sqrt A, sqrt B) of the splat with covariance (xx xy xz yy yz zz), lambda_max lm, pos_var v."""
    return math.sqrt(lm + v), math.sqrt(_lam_min(xx, xy, xz, yy, yz, zz, lm) + v)


@numba.njit(cache=True, nogil=True, inline="always")
def _level_of(sb: float, b_lo: float, step: float, top: int) -> int:
    """sqrt B's level: rounded down onto the log levels b_lo exp(step (k - 1)), 0 below b_lo, at most top."""
    kf = np.floor(math.log(max(sb, 1e-300) / b_lo) / step) + 1.0 if sb >= b_lo else 0.0
    return int(min(max(kf, 0.0), float(top)))


@numba.njit(cache=True, nogil=True, inline="always")
def _level_add(sa: float, sb: float, b_lo: float, step: float, best_a: np.ndarray, min_b: np.ndarray,
               count: np.ndarray) -> None:
    """Row (sqrt A, sqrt B) into its level (sqrt B rounded down onto the log levels; 0 below b_lo)."""
    k = _level_of(sb, b_lo, step, best_a.shape[0] - 1)
    if sa > best_a[k]:
        best_a[k] = sa
    if sb < min_b[k]:
        min_b[k] = sb
    count[k] += 1


@numba.njit(cache=True, nogil=True)
def _lam_min_rows(cov6: np.ndarray,  # [N, >=6] (xx xy xz yy yz zz) in columns 0..5
                  s_geo: np.ndarray,  # [N] the largest scale: lambda_max = (s_geo (1 + 1e-9))^2
                  out: np.ndarray,  # [N] float64, written: lambda_min (a lower bound)
                  ) -> None:
    """Each row's lambda_min (geometry only: it survives pos_var updates)."""
    for i in range(cov6.shape[0]):
        t = s_geo[i] * (1.0 + 1e-9)
        out[i] = _lam_min(cov6[i, 0], cov6[i, 1], cov6[i, 2], cov6[i, 3], cov6[i, 4], cov6[i, 5], t * t)


@numba.njit(cache=True, nogil=True)
def _front_levels_geo(s_geo: np.ndarray,  # [N] the largest scale: lambda_max = (s_geo (1 + 1e-9))^2
                      lam_min: np.ndarray,  # [N] float64: _lam_min_rows's
                      var: np.ndarray,  # [N] float64
                      b_lo: float, step: float, best_a: np.ndarray, min_b: np.ndarray, count: np.ndarray,
                      level: np.ndarray,  # [N] int16, written: each row's level
                      ) -> None:
    """_front_levels from the rows' kept lambda_min: a sqrt, a sqrt and a log per row (the same numbers)."""
    top = best_a.shape[0] - 1
    for i in range(s_geo.shape[0]):
        t = s_geo[i] * (1.0 + 1e-9)
        sa, sb = math.sqrt(t * t + var[i]), math.sqrt(lam_min[i] + var[i])
        level[i] = _level_of(sb, b_lo, step, top)
        _level_add(sa, sb, b_lo, step, best_a, min_b, count)


@numba.njit(cache=True, nogil=True)
def _front_update(s_geo: np.ndarray, lam_min: np.ndarray,  # [N], [N]: as _front_levels_geo's
                  var_old: np.ndarray, var: np.ndarray,  # [N] the pos_var the levels hold, the new one
                  rows: np.ndarray,  # [M] int64: the rows whose pos_var changed
                  level: np.ndarray,  # [N] int16: each row's level, updated
                  b_lo: float, step: float, best_a: np.ndarray, min_b: np.ndarray, count: np.ndarray) -> int:
    """_front_levels_geo's (best_a, min_b, count, level) for `var`, from theirs for `var_old`: each changed
    row leaves its level and joins its new one (a max / min takes a new value exactly); a level whose
    largest sqrt A or smallest sqrt B may have been the leaving row's is found again from its rows (one
    scan of `level`). The same numbers as a full pass. Returns the levels scanned again."""
    top = best_a.shape[0] - 1
    dirty = np.zeros(best_a.shape[0], np.bool_)
    for t in range(rows.shape[0]):
        i = rows[t]
        u = s_geo[i] * (1.0 + 1e-9)
        lm = u * u
        ko = level[i]
        count[ko] -= 1
        if math.sqrt(lm + var_old[i]) >= best_a[ko] or math.sqrt(lam_min[i] + var_old[i]) <= min_b[ko]:
            dirty[ko] = True  # (it may have held the level's extreme)
        sa, sb = math.sqrt(lm + var[i]), math.sqrt(lam_min[i] + var[i])
        kn = _level_of(sb, b_lo, step, top)
        level[i] = kn
        count[kn] += 1
        if sa > best_a[kn]:
            best_a[kn] = sa
        if sb < min_b[kn]:
            min_b[kn] = sb
    n_dirty = 0
    for k in range(dirty.shape[0]):
        if dirty[k]:
            best_a[k], min_b[k] = -np.inf, np.inf
            n_dirty += 1
    if n_dirty:
        for j in range(s_geo.shape[0]):
            k = level[j]
            if dirty[k]:
                u = s_geo[j] * (1.0 + 1e-9)
                sa, sb = math.sqrt(u * u + var[j]), math.sqrt(lam_min[j] + var[j])
                if sa > best_a[k]:
                    best_a[k] = sa
                if sb < min_b[k]:
                    min_b[k] = sb
    return n_dirty


@numba.njit(cache=True, nogil=True)
def _front_rows(cov6: np.ndarray,  # [N, >=6] (xx xy xz yy yz zz) in columns 0..5
                var: np.ndarray,  # [N] float64
                lam_max: np.ndarray,  # [N] float64: lambda_max (an upper bound)
                sqrt_a: np.ndarray,  # [N] float64, written
                sqrt_b: np.ndarray,  # [N] float64, written
                ) -> None:
    """_sqrt_ab of every row (the per-row values, for the tests)."""
    for i in range(cov6.shape[0]):
        sqrt_a[i], sqrt_b[i] = _sqrt_ab(cov6[i, 0], cov6[i, 1], cov6[i, 2], cov6[i, 3], cov6[i, 4], cov6[i, 5],
                                        lam_max[i], var[i])


@numba.njit(cache=True, nogil=True)
def _front_levels(cov6: np.ndarray,  # [N, >=6] (xx xy xz yy yz zz) in columns 0..5
                  var: np.ndarray,  # [N] float64
                  lam_max: np.ndarray,  # [N] float64: lambda_max (an upper bound)
                  b_lo: float, step: float,  # the levels: sqrt B >= b_lo exp(step (k - 1)) at level k >= 1
                  best_a: np.ndarray,  # [L + 1] float64 (-inf): the largest sqrt A of each level, updated
                  min_b: np.ndarray,  # [L + 1] float64 (+inf): the smallest sqrt B of each level, updated
                  count: np.ndarray,  # [L + 1] int64 (0): the rows of each level, updated
                  ) -> None:
    """Each row's (sqrt A, sqrt B) and level k (sqrt B rounded down onto the log levels; 0 below
    b_lo, at most L), and per level the largest sqrt A, the smallest sqrt B and the count."""
    for i in range(cov6.shape[0]):
        sa, sb = _sqrt_ab(cov6[i, 0], cov6[i, 1], cov6[i, 2], cov6[i, 3], cov6[i, 4], cov6[i, 5], lam_max[i], var[i])
        _level_add(sa, sb, b_lo, step, best_a, min_b, count)
