"""The conflict-aware QP's closed forms (shared.safety.qp): what is decided without a solver.

- `project_on_row_and_box`: the QP with the safety row alone (no perception rows, no further hard row)
  in closed form, on plain floats (`project_floats`);
- `best_safety_input`, `box_best`: the input box's best for a row (the brake's fallback; the row's
  feasibility test);
- `pair_infeasible`: two hard rows that cannot be met together in the box (Farkas), decided at once;
- `guess_modes`: the modes the exact solver (shared.safety.qp_exact) tries first from a point that
  breaks some hard rows.
"""

from __future__ import annotations

import math

import numpy as np

from shared.safety.qp_exact import SmallQP, mode_of_point, scale_of


def best_safety_input(A_s: np.ndarray, lo: np.ndarray, hi: np.ndarray,  # [m] each
                      fallback: np.ndarray) -> np.ndarray:  # [m] -> u [m]
    """argmax_{lo <= u <= hi} A_s u (a box vertex); components with no effect take `fallback`."""
    scale = float(np.abs(A_s).max()) if A_s.size else 0.0
    u = np.where(A_s > 0, hi, lo)
    tiny = ~(np.abs(A_s) > 1e-12 * max(scale, 1e-300))  # and NaN: a direction not to trust
    return np.where(tiny, np.clip(fallback, lo, hi), u)


def project_on_row_and_box(u_ref: np.ndarray, A_s: np.ndarray, b_s: float,  # [m], [m]
                           lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, float, np.ndarray, np.ndarray]:
    """The QP with the safety row alone, in closed form: argmin 1/2 |u - u_ref|^2 subject to
    A_s u >= b_s and lo <= u <= hi (the row attainable in the box: checked by the caller).

    KKT: u(lambda) = clip(u_ref + lambda A_s, lo, hi) for the row's multiplier lambda >= 0, and
    phi(lambda) = A_s u(lambda) is nondecreasing and piecewise linear, with breakpoints where a
    component reaches its bound. lambda = 0 when clip(u_ref) meets the row, else the root of
    phi(lambda) = b_s on the segment between two breakpoints. Returns (u, lambda, mu+, mu-), with
    u = u_ref + lambda A_s - mu+ + mu- (the paper's signs, as ConflictAwareQP). m is the robot's
    input dimension (2 to 4): plain floats, no solver, no numpy per component.
    """
    u, lam, mu_plus, mu_minus = project_floats(u_ref.tolist(), A_s.tolist(), b_s, lo.tolist(), hi.tolist())
    return np.array(u), lam, np.array(mu_plus), np.array(mu_minus)


def project_floats(r: list[float], a: list[float], b_s: float, lo_: list[float],
                    hi_: list[float]) -> tuple[list[float], float, list[float], list[float]]:
    """project_on_row_and_box on lists of floats (ConflictAwareQP.solve has them already)."""
    m = len(r)
    comps = list(zip(a, r, lo_, hi_, strict=True))

    def phi(lam: float) -> float:
        # sum_i a_i clip(r_i + lam a_i, lo_i, hi_i), left to right; the conditionals are min(max(.)) exactly
        out = 0.0
        for ai, ri, li, hi in comps:
            c = ri + lam * ai
            c = li if li > c else c
            out += ai * (hi if hi < c else c)
        return out

    lam = 0.0
    f_lo = phi(0.0)
    if f_lo < b_s:
        knots = sorted({t for i in range(m) if a[i] != 0.0
                        for t in ((lo_[i] - r[i]) / a[i], (hi_[i] - r[i]) / a[i]) if t > 0.0})
        lam_lo = 0.0
        lam = knots[-1] if knots else 0.0  # phi is flat past the last knot: the row's best, at its start
        for t in knots:
            f_t = phi(t)
            if f_t >= b_s:  # the root is on [lam_lo, t], where phi is linear
                lam = lam_lo + (b_s - f_lo) * (t - lam_lo) / (f_t - f_lo) if f_t > f_lo else t
                break
            lam_lo, f_lo = t, f_t
    v = [r[i] + lam * a[i] for i in range(m)]
    u = [min(max(v[i], lo_[i]), hi_[i]) for i in range(m)]
    mu_plus = [max(v[i] - hi_[i], 0.0) for i in range(m)]
    mu_minus = [max(lo_[i] - v[i], 0.0) for i in range(m)]
    return u, lam, mu_plus, mu_minus


def box_best(a: list[float], lo: list[float], hi: list[float]) -> float:
    """max over the box lo <= u <= hi of a^T u: float(np.maximum(a * lo, a * hi).sum()) on floats,
    bitwise (np.maximum's NaN when either product is NaN, and the sum left to right, numpy's order
    for m < 8; tests/safety/test_filter_fast_paths.py)."""
    out = 0.0
    for i in range(len(a)):
        x, y = a[i] * lo[i], a[i] * hi[i]
        t = x if x > y else (y if y >= x else math.nan)
        out = t if i == 0 else out + t
    return out


def pair_infeasible(p: SmallQP, tol: float) -> bool:
    """True when two hard rows G u >= h (and no soft rows) cannot be met together in the box, by
    more than qp_exact's acceptance tolerance `tol`: then no mode of solve_exact is accepted and
    it returns None (the caller brakes), which this decides in closed form. Farkas: the rows are
    infeasible iff some c_t = (1 - t) G_0 + t G_1, t in [0, 1], has max_box c_t u < (1 - t) h_0 + t h_1;
    phi(t) = max_box c_t u - (...) is convex and piecewise linear in t, least at t = 0, 1 or where a
    component of c_t changes sign. Relaxed by tol (box and rows, as solve_exact accepts), phi gains
    at most tol (|c_t|_1 + 1): asked below -2 tol (|c_t|_1 + 1), so False whenever in doubt."""
    if len(p.h) != 2 or len(p.s) or not np.isfinite(p.h).all():
        return False
    g0, g1 = p.G[0].tolist(), p.G[1].tolist()
    h0, h1 = float(p.h[0]), float(p.h[1])
    lo, hi = p.lo.tolist(), p.hi.tolist()
    ts = [0.0, 1.0] + [a / (a - b) for a, b in zip(g0, g1, strict=True) if a != b and 0.0 < a / (a - b) < 1.0]
    for t in ts:
        c = [(1.0 - t) * a + t * b for a, b in zip(g0, g1, strict=True)]
        best = sum(max(cj * lj, cj * uj) for cj, lj, uj in zip(c, lo, hi, strict=True))
        if best - ((1.0 - t) * h0 + t * h1) < -2.0 * tol * (sum(abs(cj) for cj in c) + 1.0):
            return True
    return False


def guess_modes(p: SmallQP, u: np.ndarray) -> list[tuple[tuple[int, ...], int]]:  # u [m]
    """Modes to try first from a point u that breaks some hard rows (the answer before they were added):
    its active set with those rows as equalities; its active rows alone with them; them alone. A mode
    is only ever a guess: solve_exact accepts it only where it meets the KKT conditions."""
    m = len(p.r)
    tol = 1e-9 * scale_of(p)
    eq, pattern = mode_of_point(p, u, tol)
    broken = [2 * m + j for j in range(len(p.h)) if float(p.G[j] @ u) < p.h[j] - tol]
    rows = [e for e in eq if e >= 2 * m]
    out = [tuple(sorted({*eq, *broken})), tuple(sorted({*rows, *broken})), tuple(broken)]
    return [(e, pattern) for e in dict.fromkeys(out)]
