"""An exact solver for the small QPs of the safety filter (shared.safety.qp.ConflictAwareQP):

    minimize_u  1/2 |u - r|^2 + sum_k w_k max(0, b_k - A_k u)^q_k      (soft rows, q = 1 or 2)
    subject to  G_j u >= h_j   (hard rows: safety, a fleet's pair rows, "hard" perception)
                lo <= u <= hi

which is the QP in (u, delta) with delta_k = max(0, b_k - A_k u) eliminated. The objective is
strictly convex in u, so the answer is unique, and it is the point that meets the KKT conditions.

A *mode* fixes, for every constraint, which side of it the answer lies on: a hard row or a box
bound is active (an equality) or not; a soft row is off (A u >= b, lambda = 0), on (A u <= b:
lambda = w for q = 1, the penalty w (b - A u)^2 for q = 2) or, for q = 1 only, at its kink
(A u = b, 0 <= lambda <= w). Given a mode, the KKT conditions are one linear system,

    [Q  -N^T] [u     ]   [c  ]      Q = I + sum_{q=2, on} 2 w A^T A,
    [N   0  ] [lambda] = [h_E],     c = r + sum_{q=2, on} 2 w b A^T + sum_{q=1, on} w A^T,

with N the normals of the equalities (box bounds as e_i u >= lo_i and -e_i u >= -hi_i). A mode
is accepted when its solution is primal feasible (every row and bound, and each soft row on the
side its mode says), its multipliers are >= 0 (a kink's <= w), and the system's residual is at
round-off, all to TOL relative to the problem's scale (then, before the problem is called
infeasible, LOOSE_TOL). Some mode with linearly independent
equalities (at most m of them) meets these conditions whenever the problem is feasible (a vertex
of the polyhedron of valid multipliers), so trying the modes level by level (0, 1, ..., m
equalities), each level as one batched linear solve, finds the answer or proves that the hard
rows cannot be met in the box. A warm start tries the last answer's mode first.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

TOL = 1e-10  # KKT tolerance, relative to the problem's scale
STRICT = 1e-12  # a violation of a bound or hard row that is round-off, relative to the scale
LOOSE_TOL = 1e-7  # the second pass, before a problem is called infeasible: an ill-conditioned mode (a
#                   vertex fixed through a row with a tiny coefficient) meets the KKT conditions to ~1e-10


@dataclass(frozen=True)
class SmallQP:
    """The problem data; soft rows carry (A, b, w, q)."""
    r: np.ndarray  # [m] u_ref
    G: np.ndarray  # [J, m] hard rows G u >= h
    h: np.ndarray  # [J]
    S: np.ndarray  # [P, m] soft rows S u + delta >= s
    s: np.ndarray  # [P]
    w: np.ndarray  # [P] slack weights (>= 0)
    q: tuple[int, ...]  # [P] 1 (linear slack cost) or 2 (quadratic)
    lo: np.ndarray  # [m]
    hi: np.ndarray  # [m]

    def key(self) -> tuple[int, int, tuple[int, ...]]:
        return len(self.r), len(self.h), self.q


@dataclass(frozen=True)
class ExactSolution:
    u: np.ndarray  # [m]
    lambda_hard: np.ndarray  # [J] multipliers of the hard rows
    lambda_soft: np.ndarray  # [P] multipliers of the soft rows (S u + delta >= s)
    delta: np.ndarray  # [P] slacks max(0, s - S u)
    mu_plus: np.ndarray  # [m] multipliers of u <= hi
    mu_minus: np.ndarray  # [m] multipliers of u >= lo
    objective: float
    mode: tuple[tuple[int, ...], int]  # (equalities as pool indices, soft rows "on" as a bit mask)
    n_tried: int  # modes whose linear system was solved


@dataclass(frozen=True)
class _Level:
    eq: np.ndarray  # [B, k] pool indices of the equalities
    pattern: np.ndarray  # [B] bit mask of the soft rows that are on (0 for a row at its kink)


_LEVELS: dict[tuple[int, int, tuple[int, ...]], list[_Level]] = {}


def _pool_size(m: int, J: int, q: tuple[int, ...]) -> int:
    return 2 * m + J + len(q)


def _levels(key: tuple[int, int, tuple[int, ...]]) -> list[_Level]:
    """All modes with k = 0..m independent-able equalities, by level; cached per problem shape.
    The pool: [lo_0..lo_{m-1}, hi_0..hi_{m-1}, hard rows, soft kinks]; a soft row with q = 2
    has no kink, and lo_i, hi_i never together."""
    if key in _LEVELS:
        return _LEVELS[key]
    m, J, q = key
    P = len(q)
    pool = [i for i in range(2 * m + J)] + [2 * m + J + k for k in range(P) if q[k] == 1]
    out = []
    for k in range(min(m, len(pool)) + 1):
        eqs, pats = [], []
        for comb in itertools.combinations(pool, k):
            boxes = [c for c in comb if c < 2 * m]
            if len({c % m for c in boxes}) < len(boxes):
                continue
            kinks = {c - 2 * m - J for c in comb if c >= 2 * m + J}
            free = [p for p in range(P) if p not in kinks]
            for on in itertools.product((0, 1), repeat=len(free)):
                eqs.append(comb)
                pats.append(sum(1 << p for p, o in zip(free, on, strict=True) if o))
        out.append(_Level(np.array(eqs, dtype=np.int64).reshape(len(eqs), k), np.array(pats, dtype=np.int64)))
    _LEVELS[key] = out
    return out


def scale_of(p: SmallQP) -> float:
    """The magnitude the tolerances are relative to: 1, |r|, the box, and each row's |A|, |A|^2, |b|."""
    vals = [1.0] + [abs(v) for v in p.r.tolist() + p.lo.tolist() + p.hi.tolist()]
    for M, v in ((p.G, p.h), (p.S, p.s)):
        if len(v):
            a = max(abs(x) for x in M.ravel().tolist())
            vals += [a, a * a] + [abs(x) for x in v.tolist()]
    return max(vals)


def _try(p: SmallQP, eq: np.ndarray, pattern: np.ndarray,  # [B, k], [B]
         tol: float) -> tuple[int, np.ndarray, np.ndarray] | None:
    """Solve the KKT systems of a batch of modes; the index of the accepted one with the lowest
    objective, with its (u, lambda), or None."""
    m, J, P = len(p.r), len(p.h), len(p.s)
    B, k = eq.shape
    if B == 0:
        return None
    # the pool's normals and right-hand sides
    eye = np.eye(m)
    Npool = np.concatenate([eye, -eye, p.G.reshape(J, m), p.S.reshape(P, m)])
    hpool = np.concatenate([p.lo, -p.hi, p.h, p.s])
    on = ((pattern[:, None] >> np.arange(P)[None, :]) & 1).astype(bool)  # [B, P]
    q2 = np.array([qq == 2 for qq in p.q], dtype=bool)
    wq2 = np.where(q2, 2.0 * p.w, 0.0)
    wq1 = np.where(q2, 0.0, p.w)
    # Q = I + sum_{q2 on} 2w S^T S;  c = r + sum_{q2 on} 2 w s S + sum_{q1 on} w S
    coef2 = on * wq2[None, :]  # [B, P]
    Q = np.broadcast_to(eye, (B, m, m)) + np.einsum("bp,pi,pj->bij", coef2, p.S, p.S)
    c = p.r[None, :] + (coef2 * p.s[None, :]) @ p.S + (on * wq1[None, :]) @ p.S
    N = Npool[eq]  # [B, k, m]
    K = np.zeros((B, m + k, m + k))
    K[:, :m, :m] = Q
    K[:, :m, m:] = -np.transpose(N, (0, 2, 1))
    K[:, m:, :m] = N
    rhs = np.concatenate([c, hpool[eq]], axis=1)
    if k:
        gram = N @ np.transpose(N, (0, 2, 1))
        keep = np.abs(np.linalg.det(gram)) > 1e-12
        if not keep.all():
            idx = np.nonzero(keep)[0]
            if not len(idx):
                return None
            K, rhs, eq, on, Q, c, N = K[idx], rhs[idx], eq[idx], on[idx], Q[idx], c[idx], N[idx]
        else:
            idx = np.arange(B)
    else:
        idx = np.arange(B)
    try:
        sol = np.linalg.solve(K, rhs[..., None])[..., 0]
    except np.linalg.LinAlgError:
        sol = np.full(rhs.shape, np.nan)
        for b in range(len(rhs)):
            try:
                sol[b] = np.linalg.solve(K[b], rhs[b])
            except np.linalg.LinAlgError:
                pass
    u, lam = sol[:, :m], sol[:, m:]
    ok = np.isfinite(sol).all(axis=1)
    # stationarity and the equalities, at round-off
    stat = np.einsum("bij,bj->bi", Q, u) - c - np.einsum("bki,bk->bi", N, lam)
    # (a backward-stable solve leaves a residual ~ eps |K| |x|: large multipliers, a larger residual)
    lam_max = np.abs(lam).max(axis=1, initial=0.0)
    ok &= np.abs(stat).max(axis=1, initial=0.0) <= 1e3 * tol * (1.0 + lam_max)
    # primal feasibility: the box, the hard rows
    ok &= (u >= p.lo - tol).all(axis=1) & (u <= p.hi + tol).all(axis=1)
    if J:
        ok &= (u @ p.G.T >= p.h - tol).all(axis=1)
    # the multipliers: >= 0, a kink's <= w
    if k:
        is_kink = eq >= 2 * m + J
        wk = np.where(is_kink, np.concatenate([np.zeros(2 * m + J), p.w])[eq], np.inf)
        ok &= (lam >= -tol).all(axis=1) & (lam <= wk + tol).all(axis=1)
        kink = np.zeros((len(eq), P), dtype=bool)
        for j in range(k):
            col = eq[:, j] - 2 * m - J
            sel = col >= 0
            kink[np.nonzero(sel)[0], col[sel]] = True
    else:
        kink = np.zeros((len(eq), P), dtype=bool)
    if P:
        su = u @ p.S.T  # [B, P]
        ok &= np.where(kink, True, np.where(on, su <= p.s + tol, su >= p.s - tol)).all(axis=1)
    if not ok.any():
        return None
    # the least violation of the box and the hard rows first (tolerance lets an ill-conditioned mode
    # buy objective with infeasibility), then the lowest objective
    cand = np.nonzero(ok)[0]
    viol = np.maximum(np.maximum(p.lo - u[cand], u[cand] - p.hi).max(axis=1), 0.0)
    if J:
        viol = np.maximum(viol, (p.h - u[cand] @ p.G.T).max(axis=1))
    objs = np.array([objective(p, u[i]) for i in cand])
    best = int(cand[min(range(len(cand)), key=lambda i: (round(float(viol[i]) / tol, 3), objs[i]))])
    return int(idx[best]), u[best], lam[best]


def mode_multipliers(eq: tuple[int, ...], grad: Sequence[float], lam_r: Sequence[float], m: int) -> list[float]:
    """A mode's multipliers in eq's order: a lower bound's grad_i, an upper bound's -grad_i (grad = Q u - c -
    the rows' N^T lambda: 0 on the free coordinates, a bound's multiplier on a fixed one), a row's its own."""
    lam, t = [], 0
    for e in eq:
        if e < m:
            lam.append(grad[e])
        elif e < 2 * m:
            lam.append(-grad[e - m])
        else:
            lam.append(lam_r[t])
            t += 1
    return lam


def stationary_and_feasible(u: Sequence[float], free: Sequence[int], grad: Sequence[float], lam: Sequence[float],
                            lo: Sequence[float], hi: Sequence[float], G: Sequence[Sequence[float]], h: Sequence[float],
                            tol: float) -> bool:
    """Stationarity at round-off on the free coordinates, the box and the hard rows to tol (a mode's
    tests, before its multipliers' signs)."""
    m = len(u)
    stat_tol = 1e3 * tol * (1.0 + max((abs(v) for v in lam), default=0.0))
    for i in free:  # stationarity at round-off, the box
        if abs(grad[i]) > stat_tol or u[i] < lo[i] - tol or u[i] > hi[i] + tol:
            return False
    return all(sum(G[j][i] * u[i] for i in range(m)) >= h[j] - tol for j in range(len(h)))


def _try_one(p: SmallQP, eq: tuple[int, ...], pattern: int, tol: float) -> tuple[np.ndarray, np.ndarray] | None:
    """One mode (a warm start's guess): the same conditions as _try, in plain floats around one
    small linear solve (numpy's per-call cost dominates arrays of 2 to 8). Returns (u, lambda) or None."""
    m, J, P = len(p.r), len(p.h), len(p.s)
    r, lo, hi = p.r.tolist(), p.lo.tolist(), p.hi.tolist()
    G, h, S, sv, w = p.G.tolist(), p.h.tolist(), p.S.tolist(), p.s.tolist(), p.w.tolist()
    Q = [[1.0 if i == j else 0.0 for j in range(m)] for i in range(m)]
    c = list(r)
    kinks = {e - 2 * m - J for e in eq if e >= 2 * m + J}
    for j in range(P):
        if (pattern >> j) & 1 and j not in kinks:
            a = S[j]
            if p.q[j] == 2:
                for i in range(m):
                    c[i] += 2.0 * w[j] * sv[j] * a[i]
                    for i2 in range(m):
                        Q[i][i2] += 2.0 * w[j] * a[i] * a[i2]
            else:
                for i in range(m):
                    c[i] += w[j] * a[i]
    # a bound fixes its coordinate exactly; the other equalities and stationarity on the free
    # coordinates are one linear system (eliminating the bounds keeps a vertex exact where a row
    # with a tiny coefficient would otherwise move it by round-off / coefficient)
    fixed: dict[int, float] = {}
    for e in eq:
        if e < 2 * m:
            fixed[e % m] = lo[e] if e < m else hi[e - m]
    free = [i for i in range(m) if i not in fixed]
    rows: list[list[float]] = []
    rhs_e: list[float] = []
    for e in eq:
        if e >= 2 * m:
            a, b = (G[e - 2 * m], h[e - 2 * m]) if e < 2 * m + J else (S[e - 2 * m - J], sv[e - 2 * m - J])
            rows.append(a)
            rhs_e.append(b - sum(a[i] * v for i, v in fixed.items()))
    nf, kr = len(free), len(rows)
    K = [[Q[i][i2] for i2 in free] + [-rows[j][i] for j in range(kr)] for i in free] + \
        [[rows[j][i2] for i2 in free] + [0.0] * kr for j in range(kr)]
    rhs = [c[i] - sum(Q[i][i2] * v for i2, v in fixed.items()) for i in free] + rhs_e
    if nf + kr:
        try:
            sol = np.linalg.solve(np.array(K), np.array(rhs)).tolist()
        except np.linalg.LinAlgError:
            return None
    else:
        sol = []
    if not all(math.isfinite(v) for v in sol):
        return None
    u = [0.0] * m
    for i, v in fixed.items():
        u[i] = v
    for t, i in enumerate(free):
        u[i] = sol[t]
    lam_r = sol[nf:]
    grad = [sum(Q[i][i2] * u[i2] for i2 in range(m)) - c[i] - sum(rows[j][i] * lam_r[j] for j in range(kr))
            for i in range(m)]  # 0 on the free coordinates; a bound's multiplier on a fixed one
    lam = mode_multipliers(eq, grad, lam_r, m)
    if not stationary_and_feasible(u, free, grad, lam, lo, hi, G, h, tol):
        return None
    for i, e in enumerate(eq):
        if lam[i] < -tol or (e >= 2 * m + J and lam[i] > w[e - 2 * m - J] + tol):
            return None
    for j in range(P):
        if j in kinks:
            continue
        su = sum(S[j][i] * u[i] for i in range(m))
        if (su > sv[j] + tol) if (pattern >> j) & 1 else (su < sv[j] - tol):
            return None
    return np.array(u), np.array(lam)


def objective(p: SmallQP, u: np.ndarray) -> float:  # u [m]
    """1/2 |u - r|^2 + sum_k w_k delta_k^q_k with delta = max(0, s - S u)."""
    d = np.maximum(p.s - p.S @ u, 0.0) if len(p.s) else np.zeros(0)
    pen = sum(float(p.w[k]) * (float(d[k]) if p.q[k] == 1 else float(d[k]) ** 2) for k in range(len(d)))
    return 0.5 * float((u - p.r) @ (u - p.r)) + pen


def _solution(p: SmallQP, eq: tuple[int, ...], pattern: int, u: np.ndarray,  # u [m]
              lam: np.ndarray, n_tried: int) -> ExactSolution:  # lam [k]
    m, J, P = len(p.r), len(p.h), len(p.s)
    u = np.minimum(np.maximum(u, p.lo), p.hi)  # the box exactly (a mode is accepted to within tol of it)
    lam_h, lam_s = np.zeros(J), np.zeros(P)
    mu_p, mu_m = np.zeros(m), np.zeros(m)
    kinks = set()
    for e, l in zip(eq, lam.tolist(), strict=True):
        lv = max(l, 0.0)
        if e < m:
            mu_m[e] = lv
        elif e < 2 * m:
            mu_p[e - m] = lv
        elif e < 2 * m + J:
            lam_h[e - 2 * m] = lv
        else:
            lam_s[e - 2 * m - J] = min(lv, float(p.w[e - 2 * m - J]))
            kinks.add(e - 2 * m - J)
    delta = np.maximum(p.s - p.S @ u, 0.0) if P else np.zeros(0)
    for k in range(P):
        if k in kinks:
            delta[k] = 0.0
        elif (pattern >> k) & 1:
            lam_s[k] = float(p.w[k]) if p.q[k] == 1 else 2.0 * float(p.w[k]) * float(delta[k])
        else:
            delta[k] = 0.0
    return ExactSolution(u=u.copy(), lambda_hard=lam_h, lambda_soft=lam_s, delta=delta, mu_plus=mu_p,
                         mu_minus=mu_m, objective=objective(p, u), mode=(tuple(int(e) for e in eq), int(pattern)),
                         n_tried=n_tried)


def solve_exact(p: SmallQP, guesses: tuple[tuple[tuple[int, ...], int], ...] = (),
                search: bool = True) -> ExactSolution | None:
    """The exact answer, or None when the hard rows cannot be met within the box. `guesses`:
    modes to try first (a warm start: the last tick's mode); search=False: the guesses only
    (None then says only that none of them is the answer)."""
    m, J = len(p.r), len(p.h)
    pool = _pool_size(m, J, p.q)
    n_tried = 0
    sc = scale_of(p)
    expanded: list[tuple[tuple[int, ...], int]] = []
    for eq, pattern in guesses:  # a point on more than m constraints (a vertex, a degenerate one): m of them
        if len(eq) <= m:
            expanded.append((eq, pattern))
        elif len(eq) <= m + 3:
            expanded += [(sub, pattern) for sub in itertools.combinations(eq, m)]
    # a mode accepted within tol but off a hard row or bound by more than round-off (STRICT) may
    # have left out a row that is active: keep looking, and return the least violation found
    best: tuple[float, ExactSolution] | None = None
    strict = STRICT * sc
    for eq, pattern in dict.fromkeys(expanded):
        if any(e >= pool for e in eq) or pattern >> len(p.s):
            continue
        one = _try_one(p, eq, pattern, TOL * sc)
        n_tried += 1
        if one is not None:
            v = violation(p, one[0])
            if v <= strict:
                return _solution(p, eq, pattern, one[0], one[1], n_tried)
            if best is None or v < best[0]:
                best = (v, _solution(p, eq, pattern, one[0], one[1], n_tried))
    for rel_tol in (TOL, LOOSE_TOL) if search else ():
        for level in _levels(p.key()):
            got = _try(p, level.eq, level.pattern, rel_tol * sc)
            n_tried += len(level.pattern)
            if got is not None:
                i = got[0]
                eq, pattern = tuple(level.eq[i].tolist()), int(level.pattern[i])
                one = _try_one(p, eq, pattern, rel_tol * sc)  # the same mode, bounds eliminated
                u, lam = (got[1], got[2]) if one is None else one
                v = violation(p, u)
                if v <= strict:
                    return _solution(p, eq, pattern, u, lam, n_tried)
                if best is None or v < best[0]:
                    best = (v, _solution(p, eq, pattern, u, lam, n_tried))
        if best is not None:
            break
    return None if best is None else best[1]


def violation(p: SmallQP, u: np.ndarray) -> float:  # u [m]
    """The largest violation of a bound or a hard row at u (0 when u meets them all)."""
    v = max(0.0, float(np.max(p.lo - u)), float(np.max(u - p.hi)))
    return max(v, float(np.max(p.h - p.G @ u))) if len(p.h) else v


def mode_of_point(p: SmallQP, u: np.ndarray, tol: float) -> tuple[tuple[int, ...], int]:  # u [m]
    """The mode a point suggests (what another solver's answer says is active): bounds and hard
    rows within tol are equalities, a soft row with q = 1 within tol is at its kink."""
    m, J = len(p.r), len(p.h)
    eq: list[int] = [i for i in range(m) if u[i] - p.lo[i] <= tol]
    eq += [m + i for i in range(m) if p.hi[i] - u[i] <= tol and i not in eq]
    eq += [2 * m + j for j in range(J) if float(p.G[j] @ u) - p.h[j] <= tol]
    pattern = 0
    for k in range(len(p.s)):
        gap = float(p.S[k] @ u) - float(p.s[k])
        if p.q[k] == 1 and abs(gap) <= tol:
            eq.append(2 * m + J + k)
        elif gap < 0.0:
            pattern |= 1 << k
    return tuple(eq), pattern
