"""The QP with hard rows alone, one guessed mode at a time, on plain floats (the filter's second solve):
the reference of shared.safety.qp_hard_kernels, which ConflictAwareQP calls (the same float operations in
numba, bitwise: tests/safety/test_qp_hard_kernels.py).

    minimize_u 1/2 |u - r|^2   subject to   G_j u >= h_j (the safety row and the backup set's further
                                            rows),  lo <= u <= hi

When the first answer (the safety row alone, in closed form) breaks a further hard row, filter_input
solves again with all of them, and the answer is nearly always the first one's active set with the
broken rows added (shared.safety.qp_closed.guess_modes). shared.safety.qp_exact verifies such a guess
through SmallQP arrays, a KKT system for numpy and a result assembled from arrays: ~0.2 ms warm, ~0.6 ms
in the loop, for m = 3 and two rows, the largest single cost of the slowest filter steps on indoor_500k.
Here the same modes (the same pool indices: lo_0..lo_m-1, hi_0..hi_m-1, then the rows) are tried with the
same acceptance as qp_exact._try_one (stationarity, the box and the rows to TOL of the problem's scale,
multipliers >= -TOL) and the same final test (no violation beyond STRICT), in floats:

    with the mode's bounds fixing their coordinates F and its rows E,  u_free = r_free + A_free^T lambda,
    (A_free A_free^T) lambda = h_E - A_F u_F - A_free r_free   (Gaussian elimination, partial pivoting).

A mode it cannot verify (none of the guesses, a singular system, more than m equalities) is left to
qp_exact: this path only ever answers with a point that meets the KKT conditions. The answer is the unique
optimum, so it is qp_exact's up to round-off (tests/safety/test_qp_hard.py).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from shared.safety.qp_exact import STRICT, TOL, mode_multipliers, stationary_and_feasible

Mode = tuple[tuple[int, ...], int]  # (equalities as pool indices, soft rows on: 0 here), qp_exact's


def scale_floats(r: Sequence[float], G: Sequence[Sequence[float]], h: Sequence[float], lo: Sequence[float],
                 hi: Sequence[float]) -> float:
    """qp_exact.scale_of on floats, for hard rows only: 1, |r|, the box, max |G|, its square, |h|."""
    out = max([1.0] + [abs(v) for v in (*r, *lo, *hi, *h)])
    if len(G):
        a = max(abs(x) for row in G for x in row)
        out = max(out, a, a * a)
    return out


def guess_modes_floats(G: Sequence[Sequence[float]], h: Sequence[float], lo: Sequence[float], hi: Sequence[float],
                       u: Sequence[float], tol: float) -> list[Mode]:
    """qp_closed.guess_modes on floats, hard rows only: u's active set with the rows it breaks, its
    active rows with them, the broken rows alone."""
    m = len(u)
    eq = [i for i in range(m) if u[i] - lo[i] <= tol]
    eq += [m + i for i in range(m) if hi[i] - u[i] <= tol and i not in eq]
    gu = [sum(a * b for a, b in zip(row, u, strict=True)) for row in G]
    eq += [2 * m + j for j in range(len(h)) if gu[j] - h[j] <= tol]
    broken = [2 * m + j for j in range(len(h)) if gu[j] < h[j] - tol]
    rows = [e for e in eq if e >= 2 * m]
    out = [tuple(sorted({*eq, *broken})), tuple(sorted({*rows, *broken})), tuple(broken)]
    return [(e, 0) for e in dict.fromkeys(out)]


def _solve_small(M: list[list[float]], y: list[float]) -> list[float] | None:
    """M x = y for a small square M (Gaussian elimination with partial pivoting); None when singular."""
    n = len(y)
    A = [row[:] + [y[i]] for i, row in enumerate(M)]
    for col in range(n):
        piv = max(range(col, n), key=lambda i: abs(A[i][col]))
        if not abs(A[piv][col]) > 1e-300:
            return None
        A[col], A[piv] = A[piv], A[col]
        for i in range(col + 1, n):
            f = A[i][col] / A[col][col]
            if f != 0.0:
                for j in range(col, n + 1):
                    A[i][j] -= f * A[col][j]
    x = [0.0] * n
    for i in range(n - 1, -1, -1):
        x[i] = (A[i][n] - sum(A[i][j] * x[j] for j in range(i + 1, n))) / A[i][i]
    return x if all(math.isfinite(v) for v in x) else None


def try_hard_mode(r: Sequence[float], G: Sequence[Sequence[float]], h: Sequence[float], lo: Sequence[float],
                  hi: Sequence[float], eq: tuple[int, ...], tol: float) -> tuple[list[float], list[float]] | None:
    """One mode (pool indices, qp_exact's): (u, lambda in eq's order) when it meets the KKT conditions
    to tol (qp_exact._try_one's tests), else None."""
    m, J = len(r), len(h)
    if len(eq) > m or any(e >= 2 * m + J or e < 0 for e in eq):
        return None
    fixed: dict[int, float] = {}
    for e in eq:
        if e < 2 * m:
            i = e % m
            if i in fixed:
                return None  # lo_i and hi_i together
            fixed[i] = lo[e] if e < m else hi[e - m]
    free = [i for i in range(m) if i not in fixed]
    rows = [G[e - 2 * m] for e in eq if e >= 2 * m]
    rhs = [h[e - 2 * m] - sum(G[e - 2 * m][i] * v for i, v in fixed.items()) for e in eq if e >= 2 * m]
    k = len(rows)
    lam_r: list[float] = []
    if k:
        if not free:
            return None
        gram = [[sum(rows[a][i] * rows[b][i] for i in free) for b in range(k)] for a in range(k)]
        y = [rhs[a] - sum(rows[a][i] * r[i] for i in free) for a in range(k)]
        got = _solve_small(gram, y)
        if got is None:
            return None
        lam_r = got
    u = [0.0] * m
    for i in range(m):
        u[i] = fixed[i] if i in fixed else r[i] + sum(lam_r[a] * rows[a][i] for a in range(k))
    grad = [u[i] - r[i] - sum(rows[a][i] * lam_r[a] for a in range(k)) for i in range(m)]
    lam = mode_multipliers(eq, grad, lam_r, m)
    if not stationary_and_feasible(u, free, grad, lam, lo, hi, G, h, tol):
        return None
    if any(v < -tol for v in lam):
        return None
    return u, lam


def hard_rows_answer(r: Sequence[float], G: Sequence[Sequence[float]], h: Sequence[float], lo: Sequence[float],
                     hi: Sequence[float], modes: Sequence[Mode],
                     sc: float) -> tuple[list[float], list[float], Mode, int] | None:
    """The first of `modes` whose point meets the KKT conditions (to TOL sc, sc = scale_floats) with no
    violation beyond STRICT sc (qp_exact.solve_exact's first test): (u clipped to the box, lambda in its
    mode's order, the mode, modes tried); None: qp_exact decides (every input finite is the caller's to check)."""
    tol, strict = TOL * sc, STRICT * sc
    n = 0
    for mode in dict.fromkeys(modes):
        eq, pattern = mode
        if pattern:
            continue
        n += 1
        got = try_hard_mode(r, G, h, lo, hi, eq, tol)
        if got is None:
            continue
        u, lam = got
        v = max([0.0] + [lo[i] - u[i] for i in range(len(u))] + [u[i] - hi[i] for i in range(len(u))]
                + [h[j] - sum(G[j][i] * u[i] for i in range(len(u))) for j in range(len(h))])
        if v <= strict:
            return [min(max(x, a), b) for x, a, b in zip(u, lo, hi, strict=True)], lam, mode, n
    return None


def hard_rows_reference(r: Sequence[float], G: Sequence[Sequence[float]], h: Sequence[float], lo: Sequence[float],
                        hi: Sequence[float], guess: Sequence[float],
                        last: Mode | None) -> tuple[list[float], list[float], Mode, int] | None:
    """The second solve as ConflictAwareQP ran it before qp_hard_kernels (its reference): None when a sum of the
    inputs is not finite (inf and NaN propagate; an overflow counts), else hard_rows_answer over the last mode
    and the guess's (guess_modes_floats)."""
    r_l, lo_l, hi_l, g_l, h_l = list(r), list(lo), list(hi), list(guess), list(h)
    G_l = [list(row) for row in G]
    if not math.isfinite(sum(r_l) + sum(lo_l) + sum(hi_l) + sum(h_l) + sum(g_l) + sum(sum(a) for a in G_l)):
        return None
    sc = scale_floats(r_l, G_l, h_l, lo_l, hi_l)
    modes = ([] if last is None else [last]) + guess_modes_floats(G_l, h_l, lo_l, hi_l, g_l, 1e-9 * sc)
    return hard_rows_answer(r_l, G_l, h_l, lo_l, hi_l, modes, sc)
