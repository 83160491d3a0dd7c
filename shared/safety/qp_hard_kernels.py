"""The filter's second solve (shared.safety.qp_hard) in one numba call: the same modes, the same tests, the
same float operations in the same order, so the same answer, bitwise (tests/safety/test_qp_hard_kernels.py
against qp_hard's Python, its reference).

On indoor_500k the second solve is the QP of ~40% of the slowest 1% of filter steps (benchmarks.filter_anatomy:
the robot rides a wall and the backup set's further rows bind), and its Python (the guesses, the Gram
systems, the KKT tests on lists of floats) cost ~40-60 us a solve against ~20 us for the first.

`_hard_answer(r, G, h, lo, hi, guess, last_eq, n_last, has_last, out_u, out_lam, out_eq)` -> (found,
n_eq, n_tried): qp_hard's finiteness test (the sums of ConflictAwareQP._hard_rows_floats), the last mode
(has_last: a mode with no soft rows, its eq in last_eq[:n_last]), then guess_modes_floats' modes, each
tried once in that order (qp_hard.hard_rows_answer), accepted as there. found: out_u [m] the answer
clipped to the box, out_lam[:n_eq] the multipliers in the mode's order, out_eq[:n_eq] the mode's pool
indices. Python's `sum` of a generator starts at the int 0 (0 + x is x, and 0.0 + x too); `max` with a
key returns the first of equals, as the loops here do.
"""

from __future__ import annotations

import functools
import math

import numba
import numpy as np
import numpy.typing as npt

from shared.osutil import clear_stale_numba_cache
from shared.safety.qp_exact import STRICT, TOL

# numba's cache does not see edits of the modules compiled in here (TOL and STRICT are frozen into it)
clear_stale_numba_cache(__file__, ("shared.safety.qp_exact",))

MAX_MODES = 4  # the last mode and the guess's three


@numba.njit(cache=True)
def _solve_small(M: np.ndarray, n: int, x: np.ndarray) -> bool:  # M [>= n, >= n + 1] (overwritten), x [>= n]
    """qp_hard._solve_small: M[:n, :n] x = M[:n, n] by Gaussian elimination with partial pivoting, in place;
    False when singular or the answer is not finite."""
    for col in range(n):
        piv = col
        best = abs(M[col, col])
        for i in range(col + 1, n):
            if abs(M[i, col]) > best:
                best = abs(M[i, col])
                piv = i
        if not abs(M[piv, col]) > 1e-300:
            return False
        if piv != col:
            for j in range(n + 1):
                M[col, j], M[piv, j] = M[piv, j], M[col, j]
        for i in range(col + 1, n):
            f = M[i, col] / M[col, col]
            if f != 0.0:
                for j in range(col, n + 1):
                    M[i, j] -= f * M[col, j]
    for i in range(n - 1, -1, -1):
        acc = 0.0
        for j in range(i + 1, n):
            acc += M[i, j] * x[j]
        x[i] = (M[i, n] - acc) / M[i, i]
    for i in range(n):
        if not math.isfinite(x[i]):
            return False
    return True


@numba.njit(cache=True)
def _try_mode(r: np.ndarray, G: np.ndarray, h: np.ndarray, lo: np.ndarray, hi: np.ndarray,  # [m], [J, m], [J], [m] x 2
              eq: np.ndarray, n_eq: int, tol: float, u: np.ndarray, lam: np.ndarray) -> bool:  # [>= n_eq], [m] x 2
    """qp_hard.try_hard_mode: u [m] and lam[:n_eq] (in eq's order) when the mode meets the KKT conditions."""
    m, J = r.shape[0], h.shape[0]
    if n_eq > m:
        return False
    is_fixed = np.zeros(m, dtype=np.bool_)
    fixed_val = np.zeros(m)
    fixed_order = np.empty(m, dtype=np.int64)  # the fixed coordinates in eq's order (a dict's insertion order)
    n_fixed = 0
    row_of = np.empty(n_eq, dtype=np.int64)
    k = 0
    for t in range(n_eq):
        e = eq[t]
        if e >= 2 * m + J or e < 0:
            return False
    for t in range(n_eq):
        e = eq[t]
        if e < 2 * m:
            i = e % m
            if is_fixed[i]:
                return False  # lo_i and hi_i together
            is_fixed[i] = True
            fixed_val[i] = lo[e] if e < m else hi[e - m]
            fixed_order[n_fixed] = i
            n_fixed += 1
        else:
            row_of[k] = e - 2 * m
            k += 1
    n_free = m - n_fixed
    lam_r = np.zeros(k)
    if k:
        if n_free == 0:
            return False
        M = np.empty((k, k + 1))
        for a in range(k):
            ja = row_of[a]
            for b in range(k):
                jb = row_of[b]
                acc = 0.0
                for i in range(m):
                    if not is_fixed[i]:
                        acc += G[ja, i] * G[jb, i]
                M[a, b] = acc
            acc = 0.0
            for t in range(n_fixed):
                i = fixed_order[t]
                acc += G[ja, i] * fixed_val[i]
            rhs = h[ja] - acc
            acc = 0.0
            for i in range(m):
                if not is_fixed[i]:
                    acc += G[ja, i] * r[i]
            M[a, k] = rhs - acc
        if not _solve_small(M, k, lam_r):
            return False
    grad = np.empty(m)
    for i in range(m):
        if is_fixed[i]:
            u[i] = fixed_val[i]
        else:
            acc = 0.0
            for a in range(k):
                acc += lam_r[a] * G[row_of[a], i]
            u[i] = r[i] + acc
    for i in range(m):
        acc = 0.0
        for a in range(k):
            acc += G[row_of[a], i] * lam_r[a]
        grad[i] = u[i] - r[i] - acc
    # qp_exact.mode_multipliers: a lower bound's grad_i, an upper bound's -grad_i, a row's own
    t_r = 0
    for t in range(n_eq):
        e = eq[t]
        if e < m:
            lam[t] = grad[e]
        elif e < 2 * m:
            lam[t] = -grad[e - m]
        else:
            lam[t] = lam_r[t_r]
            t_r += 1
    # qp_exact.stationary_and_feasible
    big = 0.0
    for t in range(n_eq):
        if abs(lam[t]) > big:
            big = abs(lam[t])
    stat_tol = 1e3 * tol * (1.0 + big)
    for i in range(m):
        if not is_fixed[i] and (abs(grad[i]) > stat_tol or u[i] < lo[i] - tol or u[i] > hi[i] + tol):
            return False
    for j in range(J):
        acc = 0.0
        for i in range(m):
            acc += G[j, i] * u[i]
        if not acc >= h[j] - tol:
            return False
    for t in range(n_eq):
        if lam[t] < -tol:
            return False
    return True


@numba.njit(cache=True)
def _add_mode(modes: np.ndarray, lens: np.ndarray, n_modes: int, cand: np.ndarray, n_cand: int) -> int:
    """Append cand[:n_cand] to modes unless it is there already (dict.fromkeys' dedup); the new count."""
    for q in range(n_modes):
        if lens[q] == n_cand:
            same = True
            for t in range(n_cand):
                if modes[q, t] != cand[t]:
                    same = False
                    break
            if same:
                return n_modes
    for t in range(n_cand):
        modes[n_modes, t] = cand[t]
    lens[n_modes] = n_cand
    return n_modes + 1


@numba.njit(cache=True)
def _sorted_union(a: np.ndarray, n_a: int, b: np.ndarray, n_b: int, out: np.ndarray) -> int:
    """tuple(sorted({*a, *b})) into out; its length."""
    n = 0
    for src, k in ((a, n_a), (b, n_b)):
        for t in range(k):
            v = src[t]
            seen = False
            for s in range(n):
                if out[s] == v:
                    seen = True
                    break
            if not seen:
                out[n] = v
                n += 1
    for s in range(1, n):  # insertion sort: a handful of entries
        v = out[s]
        q = s - 1
        while q >= 0 and out[q] > v:
            out[q + 1] = out[q]
            q -= 1
        out[q + 1] = v
    return n


@numba.njit(cache=True, inline="always")
def _sum(v: np.ndarray) -> float:  # [k]: Python's sum, left to right
    acc = 0.0
    for x in v:
        acc += x
    return acc


@numba.njit(cache=True, inline="always")
def _abs_max(v: np.ndarray) -> float:  # [k]: max |v_i|, 0 when empty
    out = 0.0
    for x in v:
        out = max(out, abs(x))
    return out


@numba.njit(cache=True)
def _hard_answer(r: np.ndarray, G: np.ndarray, h: np.ndarray, lo: np.ndarray, hi: np.ndarray,  # [m] [J, m] [J] [m] [m]
                 guess: np.ndarray, last_eq: np.ndarray, n_last: int, has_last: bool,  # [m], [>= n_last]
                 out_u: np.ndarray, out_lam: np.ndarray, out_eq: np.ndarray) -> tuple[bool, int, int]:  # [m], [m] x 2
    """The module docstring's call: (found, n_eq, n_tried)."""
    m, J = r.shape[0], h.shape[0]
    # _hard_rows_floats' test: a sum is finite only where every term is (an overflow counts as not finite)
    tot = _sum(r)
    tot += _sum(lo)
    tot += _sum(hi)
    tot += _sum(h)
    tot += _sum(guess)
    acc_g = 0.0
    for j in range(J):
        acc = 0.0
        for i in range(m):
            acc += G[j, i]
        acc_g += acc
    if not math.isfinite(tot + acc_g):
        return False, 0, 0
    # qp_hard.scale_floats
    sc = max(max(max(max(1.0, _abs_max(r)), _abs_max(lo)), _abs_max(hi)), _abs_max(h))
    if J:
        a = 0.0
        for j in range(J):
            for i in range(m):
                a = max(a, abs(G[j, i]))
        sc = max(sc, max(a, a * a))
    # the modes: the last, then qp_hard.guess_modes_floats' (u's active set with the rows it breaks, its
    # active rows with them, the broken rows alone)
    width = 2 * m + J
    modes = np.empty((MAX_MODES, max(width, n_last)), dtype=np.int64)
    lens = np.zeros(MAX_MODES, dtype=np.int64)
    n_modes = 0
    if has_last:
        n_modes = _add_mode(modes, lens, 0, last_eq, n_last)
    gtol = 1e-9 * sc
    eq = np.empty(width, dtype=np.int64)
    n_e = 0
    for i in range(m):
        if guess[i] - lo[i] <= gtol:
            eq[n_e] = i
            n_e += 1
    n_lo = n_e
    for i in range(m):
        if hi[i] - guess[i] <= gtol:
            lo_active = False
            for t in range(n_lo):
                if eq[t] == i:
                    lo_active = True
            if not lo_active:
                eq[n_e] = m + i
                n_e += 1
    broken = np.empty(J, dtype=np.int64)
    n_b = 0
    rows = np.empty(width, dtype=np.int64)
    n_r = 0
    for j in range(J):
        acc = 0.0
        for i in range(m):
            acc += G[j, i] * guess[i]
        if acc - h[j] <= gtol:
            eq[n_e] = 2 * m + j
            n_e += 1
            rows[n_r] = 2 * m + j
            n_r += 1
        if acc < h[j] - gtol:
            broken[n_b] = 2 * m + j
            n_b += 1
    cand = np.empty(width, dtype=np.int64)
    n_c = _sorted_union(eq, n_e, broken, n_b, cand)
    n_modes = _add_mode(modes, lens, n_modes, cand, n_c)
    n_c = _sorted_union(rows, n_r, broken, n_b, cand)
    n_modes = _add_mode(modes, lens, n_modes, cand, n_c)
    n_modes = _add_mode(modes, lens, n_modes, broken, n_b)
    # qp_hard.hard_rows_answer
    tol, strict = TOL * sc, STRICT * sc
    u = np.empty(m)
    lam = np.empty(width)
    for q in range(n_modes):
        n_eq = lens[q]
        if not _try_mode(r, G, h, lo, hi, modes[q], n_eq, tol, u, lam):
            continue
        v = 0.0
        for i in range(m):
            v = max(v, lo[i] - u[i])
        for i in range(m):
            v = max(v, u[i] - hi[i])
        for j in range(J):
            acc = 0.0
            for i in range(m):
                acc += G[j, i] * u[i]
            v = max(v, h[j] - acc)
        if v <= strict:
            for i in range(m):
                out_u[i] = min(max(u[i], lo[i]), hi[i])
            for t in range(n_eq):
                out_lam[t] = lam[t]
                out_eq[t] = modes[q, t]
            return True, n_eq, q + 1
    return False, 0, n_modes


Mode = tuple[tuple[int, ...], int]  # qp_exact's (equalities as pool indices, soft rows on)


def hard_answer(r: npt.ArrayLike, G: npt.ArrayLike, h: npt.ArrayLike, lo: npt.ArrayLike,  # [m] [J, m] [J] [m]
                hi: npt.ArrayLike, guess: npt.ArrayLike,  # [m] [m]
                last: Mode | None) -> tuple[list[float], list[float], Mode, int] | None:
    """_hard_answer as qp_hard.hard_rows_reference answers: (u, lambda in the mode's order, the mode, modes
    tried) or None. `last` is tried first unless it has soft rows on (qp_hard skips those). Every array is
    handed over as a new writable C array: one compiled signature (the models' input boxes are read-only
    arrays, another numba type, which would be loaded or compiled on the tick of the first second solve)."""
    f64 = np.float64
    r_a, h_a = np.array(r, dtype=f64), np.array(h, dtype=f64)
    m = len(r_a)
    has_last = bool(last is not None and last[1] == 0)
    last_eq = np.array(last[0] if last is not None and has_last else (), dtype=np.int64)
    out_u, out_lam, out_eq = np.empty(m), np.empty(m), np.empty(m, dtype=np.int64)
    found, n_eq, n_tried = _hard_answer(r_a, np.array(G, dtype=f64).reshape(len(h_a), m), h_a,
                                        np.array(lo, dtype=f64), np.array(hi, dtype=f64),
                                        np.array(guess, dtype=f64), last_eq, len(last_eq), has_last,
                                        out_u, out_lam, out_eq)
    if not found:
        return None
    return out_u.tolist(), out_lam[:n_eq].tolist(), (tuple(out_eq[:n_eq].tolist()), 0), n_tried


@functools.cache
def warm_up() -> None:
    """Load _hard_answer from numba's cache (or compile it) once per process, before a tick needs it:
    ConflictAwareQP calls it when it is built (the first second solve of a loop would pay ~10 ms, or the
    compile on a fresh checkout)."""
    hard_answer(np.zeros(2), [[1.0, 1.0]], [0.0], -np.ones(2), np.ones(2), np.zeros(2), None)
