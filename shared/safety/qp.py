"""The conflict-aware CBF-QP (paper eq. 2), solved exactly (shared.safety.qp_exact: the KKT
system of one mode of the constraints at a time, accepted only when it meets the KKT conditions;
the last tick's mode first, then the modes proxsuite's answer suggests, then every mode level by
level): the one QP of the safety filter, for a robot alone and for a robot of a fleet.
method="proxsuite" keeps the dense proxsuite solve described below alone (warm-started, cold
re-solve); it was wrong on ~1% of instances of the rows' shape (issue 29; benchmarks/qp_exact.py).

    minimize_{u, d_pi, d_eta}  1/2 |u - u_ref|^2 + w_pi d_pi^q + w_eta d_eta^q
    subject to   A_s u            >= b_s        (safety: hard)
                 A_k u            >= b_k        (further hard rows, k < K: a fleet's pair rows)
                 A_pi u  + d_pi   >= b_pi       (spatial perception: relaxed)
                 A_eta u + d_eta  >= b_eta      (angular perception: relaxed)
                 u_min <= u <= u_max,   d_pi, d_eta >= 0

The hard rows are the safety row and the list `hard` (room for K of them is made when the QP
is built: `max_hard`; a row whose b is not finite is inactive, as a pair row with no authority
has b = -inf); the soft rows are the two perception rows.

q = 1 is a linear slack cost, q = 2 a quadratic one. A perception row that is absent is
disabled (lower bound -inf) so the problem keeps its shape; "hard" perception fixes its
slack to 0. The QP object is built once per input dimension and warm-started per tick.
With no perception row (a model without a camera, perception off or its directions stale) and
no active further hard row (no robot near) the problem is the projection of u_ref on one
halfspace within the box, solved exactly in closed form (shared.safety.qp_closed.project_on_row_and_box); proxsuite
solves the rest.

Multipliers follow the paper's Lagrangian (all >= 0):
    u* = u_ref + lambda_s A_s^T + sum_k lambda_k A_k^T + lambda_pi A_pi^T + lambda_eta A_eta^T - mu+ + mu-,
    q w_pi d_pi^(q-1) = lambda_pi + nu_pi  (and for eta).
proxsuite's duals z satisfy H x + g + C^T z + z_box = 0, with z < 0 on an active lower
bound, so lambda = -z_in, mu+ = max(z_box, 0), mu- = max(-z_box, 0), nu = -z_box(slack).

proxsuite does not report infeasibility of inequality/box problems (docs/references.md §6), so
the hard safety row's feasibility within the box is decided here, in closed form: the
largest A_s u over the box is sum_j max(A_j lo_j, A_j hi_j). When it falls short of b_s,
or the solver does not converge, the answer is the model's brake input (a double
integrator decelerates at a_max against its velocity, which shrinks the curvature and
alpha' terms that made the row unattainable; a unicycle stops), or without one the box
input that maximises A_s u; never u_ref, and the status says so. The further hard rows
together may be unattainable too, which proxsuite cannot tell from a failure to converge: a
solve with such rows that fails (or leaves one unmet beyond FEAS_TOL) is "safety_infeasible",
and its answer the brake input, which meets every pair row whose barrier is >= 0
(shared.safety.fleet).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import proxsuite

from shared.safety.cbf import Row, short_dot
from shared.safety.interfaces import Status
from shared.safety.qp_closed import best_safety_input, box_best, guess_modes, pair_infeasible, project_floats
from shared.safety.qp_exact import LOOSE_TOL, SmallQP, mode_of_point, scale_of, solve_exact
from shared.safety.qp_hard_kernels import hard_answer
from shared.safety.qp_hard_kernels import warm_up as warm_up_hard_answer

_INF = np.inf
FEAS_TOL = 1e-7  # safety row residual tolerated on a solved QP
METHODS = ("exact", "proxsuite_kkt", "proxsuite")


@dataclass(frozen=True)
class QPResult:
    u: np.ndarray  # [m] the filtered input
    delta_pi: float
    delta_eta: float
    lambda_s: float
    lambda_pi: float
    lambda_eta: float
    mu_plus: np.ndarray  # [m] multipliers of u <= u_max
    mu_minus: np.ndarray  # [m] multipliers of u >= u_min
    nu_pi: float
    nu_eta: float
    status: Status  # "ok" | "safety_infeasible" | "solver_failed"
    iterations: int
    solve_ms: float
    safety_residual: float  # A_s u - b_s (>= 0 when the safety row holds)
    extra: dict[str, Any] = field(default_factory=dict)
    lambda_hard: np.ndarray = field(default_factory=lambda: np.zeros(0))  # [K] multipliers of the further hard rows
    hard_residuals: np.ndarray = field(default_factory=lambda: np.zeros(0))  # [K] A_k u - b_k (>= 0 when met;
    #                                                                           0 for an inactive row)


class ConflictAwareQP:
    """Build once per input dimension m (and room for `max_hard` further hard rows: a fleet
    robot's pair rows, shared.safety.fleet.MAX_PAIR_ROWS); call `solve` every tick."""

    def __init__(self, m: int, max_iter: int = 200, eps_abs: float = 1e-9, closed_form: bool = True,
                 max_hard: int = 0, method: str = "proxsuite_kkt") -> None:
        if method not in METHODS:
            raise ValueError(f"method: one of {METHODS}, got {method!r}")
        self.m = m
        # "proxsuite_kkt" (the default): the last tick's mode, then proxsuite's answer's modes, solved
        # and KKT-checked by qp_exact, which enumerates every mode when they fail; "exact": the last
        # tick's mode, then the enumeration (no proxsuite: 5x slower on a cold solve); "proxsuite":
        # proxsuite alone (the old path, wrong on ~1% of instances, kept for comparison)
        self.method = method
        self._last_mode: tuple[tuple[int, ...], int] | None = None
        self._mode_key: tuple[int, int, tuple[int, ...]] | None = None
        self.max_hard = max_hard
        if max_hard:
            warm_up_hard_answer()  # the second solve's kernel, loaded before the first tick that needs it
        self.n_in = 3 + max_hard  # the inequality rows: safety, pi, eta, then the further hard rows
        # with no perception row the problem is a projection on one halfspace and the box: solved
        # exactly by project_on_row_and_box (tests/safety/test_qp_closed_form.py, against proxsuite
        # and the KKT conditions), ~10x cheaper than proxsuite's set-up and its Python around it
        self.closed_form = closed_form
        self.n = m + 2
        self._max_iter, self._eps_abs = max_iter, eps_abs
        # proxsuite is given only the rows in use: safety, pi, eta and the active further rows (zero
        # rows with no bounds made its infeasibility detection run 214,382 inner iterations, 2.5 s,
        # on a hard-perception tick with room for 6 rows); a new row count is a new (cold) object
        self._rows_in_qp = 3
        self._qp = self._new_qp(3)
        self._qp_used = False
        self._initialised = False
        self.n_warm_failures = 0  # warm-started solves that failed (then re-solved cold)
        self.n_cold_rescues = 0  # ... of which the cold solve succeeded
        self._H = np.zeros((self.n, self.n))
        self._H[:m, :m] = np.eye(m)  # the input block of ||u - u_ref||^2; only the slacks' entries change
        self._H_sent: np.ndarray | None = None  # the H proxsuite holds (update() skips an unchanged H)
        self._g = np.zeros(self.n)
        self._C = np.zeros((self.n_in, self.n))
        self._C[1, m] = 1.0
        self._C[2, m + 1] = 1.0
        self._l = np.zeros(self.n_in)
        self._u = np.full(self.n_in, _INF)
        self._lb = np.zeros(self.n)
        self._ub = np.zeros(self.n)

    def _new_qp(self, n_rows: int) -> Any:
        qp = proxsuite.proxqp.dense.QP(self.n, 0, n_rows, True)
        s = qp.settings
        s.eps_abs = self._eps_abs
        s.eps_rel = 0.0
        s.max_iter = self._max_iter
        s.initial_guess = proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
        s.verbose = False
        # primal/dual residuals alone let the complementarity gap sit at ~1e-5 with a
        # linear (q = 1) slack cost; check the duality gap too so multipliers are exact
        s.check_duality_gap = True
        s.eps_duality_gap_abs = self._eps_abs
        s.eps_duality_gap_rel = 0.0
        return qp

    def solve(self, u_ref: np.ndarray, safety: Row, u_min: np.ndarray, u_max: np.ndarray,
              perception_pi: Row | None = None, perception_eta: Row | None = None,
              w_pi: float = 1.0, w_eta: float = 1.0, q: int = 2, hard_perception: bool = False,
              brake: np.ndarray | None = None, hard: Sequence[Row] = (),
              guess: np.ndarray | None = None) -> QPResult:
        """One tick. `brake` is the model's fail-safe input for when the hard rows cannot be
        met (None: the box vertex that maximises A_s u); `hard`: the further hard rows (at most
        max_hard; those whose b is not finite are inactive). `guess` [m]: a point whose active set,
        with the rows it breaks, is tried first (the answer without the further rows, which
        filter_input has): when it meets the KKT conditions it is the answer (the optimum is unique),
        and proxsuite's cold solve (0.5-1 ms) is skipped."""
        t0 = time.perf_counter()
        m = self.m
        if len(hard) > self.max_hard:
            raise ValueError(f"hard: at most {self.max_hard} rows, got {len(hard)}")
        active = [i for i, r in enumerate(hard) if math.isfinite(r.b)]
        u_ref = np.asarray(u_ref, dtype=np.float64)
        A_s = np.asarray(safety.A, dtype=np.float64)
        u_min = np.asarray(u_min, dtype=np.float64)
        u_max = np.asarray(u_max, dtype=np.float64)
        # m is 2 to 4: the closed-form path works on lists of floats (numpy's per-call cost dominates)
        a_l, lo_l, hi_l = A_s.tolist(), u_min.tolist(), u_max.tolist()
        # 1. Is the hard row attainable within the box at all?
        best = box_best(a_l, lo_l, hi_l)
        if not best >= safety.b - FEAS_TOL * max(1.0, abs(safety.b)):  # or NaN, a broken row: brake
            u = best_safety_input(A_s, u_min, u_max, np.zeros(m)) if brake is None else np.clip(brake, u_min, u_max)
            return self._fallback(u, A_s, safety.b, "safety_infeasible", t0, hard=hard, active=active)
        # 2. The QP: in closed form with the safety row alone, else proxsuite
        if self.closed_form and perception_pi is None and perception_eta is None and not active:
            u_l, lam, mu_plus, mu_minus = project_floats(u_ref.tolist(), a_l, float(safety.b), lo_l, hi_l)
            u = np.array(u_l)
            if not (all(math.isfinite(c) for c in u_l) and math.isfinite(lam)):  # a NaN input: never "ok", brake
                u = best_safety_input(A_s, u_min, u_max, np.zeros(m)) if brake is None else np.clip(brake, u_min, u_max)
                return self._fallback(u, A_s, safety.b, "solver_failed", t0, hard=hard)
            return QPResult(u=u, delta_pi=0.0, delta_eta=0.0, lambda_s=lam, lambda_pi=0.0, lambda_eta=0.0,
                            mu_plus=np.array(mu_plus), mu_minus=np.array(mu_minus), nu_pi=0.0, nu_eta=0.0,
                            status="ok", iterations=0, solve_ms=(time.perf_counter() - t0) * 1e3,
                            safety_residual=float(A_s @ u - safety.b), extra={"closed_form": True},
                            lambda_hard=np.zeros(len(hard)), hard_residuals=np.zeros(len(hard)))
        if self.method != "proxsuite":
            return self._solve_exact(u_ref, safety, hard, active, u_min, u_max, perception_pi, perception_eta,
                                     w_pi, w_eta, q, hard_perception, brake, t0, guess)
        return self._solve_proxsuite(u_ref, safety, hard, active, u_min, u_max, perception_pi, perception_eta,
                                     w_pi, w_eta, q, hard_perception, brake, t0)

    def _solve_proxsuite(self, u_ref: np.ndarray, safety: Row, hard: Sequence[Row], active: list[int],  # u_ref [m]
                         u_min: np.ndarray, u_max: np.ndarray,  # [m] each
                         perception_pi: Row | None, perception_eta: Row | None, w_pi: float, w_eta: float,
                         q: int, hard_perception: bool, brake: np.ndarray | None, t0: float) -> QPResult:
        m = self.m
        A_s = np.asarray(safety.A, dtype=np.float64)
        H, g, C, l, ub = self._H, self._g, self._C, self._l, self._ub
        g[:m] = -u_ref
        C[0, :m] = A_s
        l[0] = safety.b
        C[3:, :m] = 0.0
        l[3:] = -_INF  # an unused or inactive hard row: no lower bound
        for i in active:
            C[3 + i, :m] = hard[i].A
            l[3 + i] = hard[i].b
        for k, (row, w) in enumerate(((perception_pi, w_pi), (perception_eta, w_eta))):
            j = m + k
            if row is None:
                C[1 + k, :m] = 0.0
                l[1 + k] = -_INF
                H[j, j], g[j] = 1.0, 0.0  # slack pinned at 0 by its own cost
            else:
                C[1 + k, :m] = row.A
                l[1 + k] = row.b
                H[j, j], g[j] = (2.0 * w, 0.0) if q == 2 else (0.0, w)
        self._lb[:m], self._ub[:m] = u_min, u_max
        self._lb[m:] = 0.0
        ub[m:] = 0.0 if hard_perception else _INF
        warm = self._initialised
        res, x, ok, residual = self._solve_qp(warm, A_s, safety.b, active)
        extra: dict[str, Any] = {}
        if not ok and warm:
            # a warm start can report a feasible problem infeasible (seen: PRIMAL_INFEASIBLE
            # on 1 of 200 random instances); the row is attainable (checked above), so solve
            # again from scratch before braking
            self.n_warm_failures += 1
            res, x, ok, residual = self._solve_qp(False, A_s, safety.b, active)
            extra["cold_resolve"] = True
            if ok:
                self.n_cold_rescues += 1
        u = x[:m]
        z = np.array(res.z)
        if not ok:
            # a hard perception row can make the QP infeasible, and so can further hard rows
            # together (then "safety_infeasible": proxsuite cannot tell it from a failure); a soft
            # perception row cannot
            u = best_safety_input(A_s, u_min, u_max, np.zeros(m)) if brake is None else np.clip(brake, u_min, u_max)
            return self._fallback(u, A_s, safety.b, "safety_infeasible" if active else "solver_failed", t0,
                                  iterations=int(res.info.iter), hard=hard, active=active)
        z_in, z_box = z[:3 + len(active)], z[3 + len(active):]  # proxsuite's rows: safety, pi, eta, the active
        lambda_hard, hard_res = np.zeros(len(hard)), np.zeros(len(hard))
        for j, i in enumerate(active):
            lambda_hard[i] = max(-z_in[3 + j], 0.0)
            hard_res[i] = float(hard[i].A @ u - hard[i].b)
        return QPResult(
            u=u.copy(), delta_pi=float(x[m]), delta_eta=float(x[m + 1]),
            lambda_s=float(max(-z_in[0], 0.0)),
            lambda_pi=float(max(-z_in[1], 0.0)) if perception_pi is not None else 0.0,
            lambda_eta=float(max(-z_in[2], 0.0)) if perception_eta is not None else 0.0,
            mu_plus=np.maximum(z_box[:m], 0.0), mu_minus=np.maximum(-z_box[:m], 0.0),
            nu_pi=float(max(-z_box[m], 0.0)), nu_eta=float(max(-z_box[m + 1], 0.0)),
            status="ok", iterations=int(res.info.iter), solve_ms=(time.perf_counter() - t0) * 1e3,
            safety_residual=residual, extra=extra, lambda_hard=lambda_hard, hard_residuals=hard_res,
        )

    def _solve_qp(self, warm: bool, A_s: np.ndarray, b_s: float,  # A_s [m]
                  active: list[int]) -> tuple[Any, np.ndarray, bool, float]:
        """One proxsuite solve of the problem in the work arrays, warm-started or from scratch.
        Returns (results, x, ok, safety residual); ok needs status SOLVED, finite x and the
        hard rows (the safety row and the `active` further ones) met within FEAS_TOL."""
        H, g, lb, ub = self._H, self._g, self._lb, self._ub
        in_use = [0, 1, 2] + [3 + i for i in active]
        C, l, u_in = self._C[in_use], self._l[in_use], self._u[in_use]
        if len(in_use) != self._rows_in_qp:  # another row count: a new object, from scratch
            self._rows_in_qp = len(in_use)
            self._qp, self._qp_used, warm = self._new_qp(len(in_use)), False, False
        if warm:
            same_H = self._H_sent is not None and np.array_equal(H, self._H_sent)
            self._qp.update(H=None if same_H else H, g=g, C=C, l=l, u=u_in, l_box=lb, u_box=ub)
        else:
            if self._qp_used:  # from scratch means a new solver: init() on a used one keeps its adapted
                self._qp = self._new_qp(len(in_use))  # penalties, and failed where a new one did not (tests)
            self._qp.init(H, g, None, None, C, l, u_in, lb, ub)
            self._initialised = self._qp_used = True
        self._H_sent = H.copy()
        self._qp.solve()
        res = self._qp.results
        x = np.array(res.x)
        residual = float(A_s @ x[:self.m] - b_s) if np.isfinite(x).all() else -np.inf
        ok = (res.info.status == proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED and np.isfinite(x).all()
              and residual >= -FEAS_TOL * max(1.0, abs(b_s)))
        if ok and active:
            rows = list(range(3, 3 + len(active)))  # the active further rows, in proxsuite's rows
            b_k = l[rows]
            ok = bool((C[rows, :self.m] @ x[:self.m] - b_k >= -FEAS_TOL * np.maximum(1.0, np.abs(b_k))).all())
        return res, x, ok, residual

    def _small_qp(self, u_ref: np.ndarray, safety: Row, hard: Sequence[Row], active: list[int],  # u_ref [m]
                  u_min: np.ndarray, u_max: np.ndarray,  # [m] each
                  soft: list[tuple[int, Row, float]], hard_soft: list[tuple[int, Row]], q: int) -> SmallQP:
        """The problem for shared.safety.qp_exact: hard rows [safety, active further rows, hard
        perception rows], soft rows the relaxed perception rows."""
        m = self.m
        lead = [safety] if math.isfinite(safety.b) else []  # b = -inf: a row with no say (open space)
        hard_rows = lead + [hard[i] for i in active] + [r for _, r in hard_soft]
        G = np.array([np.asarray(r.A, dtype=np.float64) for r in hard_rows]).reshape(len(hard_rows), m)
        S = np.array([np.asarray(r.A, dtype=np.float64) for _, r, _ in soft]).reshape(len(soft), m)
        return SmallQP(r=u_ref, G=G, h=np.array([float(r.b) for r in hard_rows]), S=S,
                       s=np.array([float(r.b) for _, r, _ in soft]), w=np.array([w for _, _, w in soft]),
                       q=tuple(q for _ in soft), lo=np.asarray(u_min, dtype=np.float64),
                       hi=np.asarray(u_max, dtype=np.float64))

    def _solve_exact(self, u_ref: np.ndarray, safety: Row, hard: Sequence[Row], active: list[int],  # u_ref [m]
                     u_min: np.ndarray, u_max: np.ndarray,  # [m] each
                     perception_pi: Row | None, perception_eta: Row | None, w_pi: float, w_eta: float,
                     q: int, hard_perception: bool, brake: np.ndarray | None, t0: float,
                     guess: np.ndarray | None = None) -> QPResult:
        """The exact answer (shared.safety.qp_exact); with method "proxsuite_kkt" proxsuite's answer
        first suggests the mode. No mode meets the KKT conditions only when the hard rows cannot be
        met together in the box: then the brake, as a failed solve."""
        m = self.m
        A_s = np.asarray(safety.A, dtype=np.float64)
        rows = [(k, r, w) for k, (r, w) in enumerate(((perception_pi, w_pi), (perception_eta, w_eta))) if r is not None]
        soft = [] if hard_perception else rows
        hard_soft = [(k, r) for k, r, _ in rows] if hard_perception else []
        if not rows and guess is not None:  # hard rows alone, a guess: the float path (qp_hard) when it verifies
            fast = self._hard_rows_floats(u_ref, safety, hard, active, u_min, u_max, guess, t0)
            if fast is not None:
                return fast
        p = self._small_qp(u_ref, safety, hard, active, u_min, u_max, soft, hard_soft, q)
        finite = bool(np.isfinite(np.concatenate([p.r, p.G.ravel(), p.h, p.S.ravel(), p.s, p.w, p.lo, p.hi])).all()
                      and not math.isnan(safety.b) and np.isfinite(A_s).all())
        s0 = int(math.isfinite(safety.b))  # the safety row's place among the hard rows (0 or none)
        if finite and not soft and pair_infeasible(p, LOOSE_TOL * scale_of(p)):
            # the enumeration below would end with no mode (5-7 ms on indoor_500k): brake at once
            u = best_safety_input(A_s, u_min, u_max, np.zeros(m)) if brake is None else np.clip(brake, u_min, u_max)
            return self._fallback(u, A_s, safety.b, "safety_infeasible" if active else "solver_failed", t0,
                                  hard=hard, active=active)
        last = self._last_mode if self._mode_key == p.key() else None
        guesses: list[tuple[tuple[int, ...], int]] = [] if last is None else [last]
        if finite and guess is not None:
            guesses += guess_modes(p, np.asarray(guess, dtype=np.float64))
        extra: dict[str, Any] = {"exact": True}
        sol = None
        if finite and self.method == "proxsuite_kkt":
            # the last tick's mode; when it is not the answer, proxsuite's answer suggests one
            sol = solve_exact(p, tuple(guesses), search=False) if guesses else None
            if sol is None:
                pre = self._solve_proxsuite(u_ref, safety, hard, active, u_min, u_max, perception_pi,
                                            perception_eta, w_pi, w_eta, q, hard_perception, brake, t0)
                extra["proxsuite"] = pre.status
                sc = scale_of(p)
                guesses = [] if pre.status != "ok" else list(dict.fromkeys(
                    mode_of_point(p, pre.u, t * sc) for t in (1e-7, 1e-9, 1e-5)))
        if finite and sol is None:
            sol = solve_exact(p, tuple(guesses))
        if sol is None:
            u = best_safety_input(A_s, u_min, u_max, np.zeros(m)) if brake is None else np.clip(brake, u_min, u_max)
            return self._fallback(u, A_s, safety.b, "safety_infeasible" if active else "solver_failed", t0,
                                  hard=hard, active=active)
        self._last_mode, self._mode_key = sol.mode, p.key()
        extra["modes_tried"] = sol.n_tried
        extra["warm_hit"] = last is not None and sol.mode == last and "proxsuite" not in extra
        u = sol.u
        lam_pi = lam_eta = nu_pi = nu_eta = d_pi = d_eta = 0.0
        for j, (k, _r, w) in enumerate(soft):
            lam, d = float(sol.lambda_soft[j]), float(sol.delta[j])
            nu = max((w if q == 1 else 2.0 * w * d) - lam, 0.0)
            if k == 0:
                lam_pi, d_pi, nu_pi = lam, d, nu
            else:
                lam_eta, d_eta, nu_eta = lam, d, nu
        for j, (k, _r) in enumerate(hard_soft):
            w = w_pi if k == 0 else w_eta
            lam = float(sol.lambda_hard[s0 + len(active) + j])
            nu = max((w if q == 1 else 0.0) - lam, 0.0)
            if k == 0:
                lam_pi, nu_pi = lam, nu
            else:
                lam_eta, nu_eta = lam, nu
        lambda_hard, hard_res = np.zeros(len(hard)), np.zeros(len(hard))
        for j, i in enumerate(active):
            lambda_hard[i] = float(sol.lambda_hard[s0 + j])
            hard_res[i] = float(hard[i].A @ u - hard[i].b)
        return QPResult(
            u=u, delta_pi=d_pi, delta_eta=d_eta, lambda_s=float(sol.lambda_hard[0]) if s0 else 0.0, lambda_pi=lam_pi,
            lambda_eta=lam_eta, mu_plus=sol.mu_plus, mu_minus=sol.mu_minus, nu_pi=nu_pi, nu_eta=nu_eta,
            status="ok", iterations=sol.n_tried, solve_ms=(time.perf_counter() - t0) * 1e3,
            safety_residual=float(A_s @ u - safety.b), extra=extra, lambda_hard=lambda_hard, hard_residuals=hard_res,
        )

    def _hard_rows_floats(self, u_ref: np.ndarray, safety: Row, hard: Sequence[Row], active: list[int],  # [m]
                          u_min: np.ndarray, u_max: np.ndarray, guess: np.ndarray,  # [m] each
                          t0: float) -> QPResult | None:
        """_solve_exact's answer for hard rows alone, on floats (shared.safety.qp_hard): the last mode and
        the guess's modes, each accepted only where it meets the KKT conditions; None: _solve_exact decides."""
        m = self.m
        lead = [safety] if math.isfinite(safety.b) else []  # b = -inf: a row with no say
        rows = lead + [hard[i] for i in active]
        g_arr = np.asarray(guess, dtype=np.float64)
        if math.isnan(safety.b) or g_arr.shape != (m,):
            return None
        h = [float(r.b) for r in rows]
        key = (m, len(h), ())
        last = self._last_mode if self._mode_key == key else None
        # qp_hard's finiteness test, guesses and modes in one numba call (shared.safety.qp_hard_kernels)
        got = hard_answer(u_ref, [r.A for r in rows], h, u_min, u_max, g_arr, last)
        if got is None:
            return None
        u_l, lam, mode, n_tried = got
        self._last_mode, self._mode_key = mode, key
        mu_plus, mu_minus, lam_rows = [0.0] * m, [0.0] * m, [0.0] * len(h)
        for e, v in zip(mode[0], lam, strict=True):
            if e < m:
                mu_minus[e] = max(v, 0.0)
            elif e < 2 * m:
                mu_plus[e - m] = max(v, 0.0)
            else:
                lam_rows[e - 2 * m] = max(v, 0.0)
        s0 = len(lead)
        lambda_hard, hard_res = np.zeros(len(hard)), np.zeros(len(hard))
        for j, i in enumerate(active):
            lambda_hard[i] = lam_rows[s0 + j]
            hard_res[i] = short_dot(hard[i].A.tolist(), u_l) - hard[i].b
        return QPResult(
            u=np.array(u_l), delta_pi=0.0, delta_eta=0.0, lambda_s=lam_rows[0] if s0 else 0.0, lambda_pi=0.0,
            lambda_eta=0.0, mu_plus=np.array(mu_plus), mu_minus=np.array(mu_minus), nu_pi=0.0, nu_eta=0.0,
            status="ok", iterations=n_tried, solve_ms=(time.perf_counter() - t0) * 1e3,
            safety_residual=short_dot(safety.A.tolist(), u_l) - safety.b,
            extra={"exact": True, "floats": True, "modes_tried": n_tried,
                   "warm_hit": last is not None and mode == last},
            lambda_hard=lambda_hard, hard_residuals=hard_res)

    def _fallback(self, u: np.ndarray, A_s: np.ndarray, b_s: float,  # u, A_s [m]
                  status: Status, t0: float, iterations: int = 0, hard: Sequence[Row] = (),
                  active: Sequence[int] = ()) -> QPResult:
        self._initialised = False  # do not warm start from a failed solve
        self._last_mode = None
        zero = np.zeros(self.m)
        hard_res = np.zeros(len(hard))
        for i in active:
            hard_res[i] = float(hard[i].A @ u - hard[i].b)
        return QPResult(u=u, delta_pi=0.0, delta_eta=0.0, lambda_s=0.0, lambda_pi=0.0, lambda_eta=0.0,
                        mu_plus=zero, mu_minus=zero.copy(), nu_pi=0.0, nu_eta=0.0, status=status,
                        iterations=iterations, solve_ms=(time.perf_counter() - t0) * 1e3,
                        safety_residual=float(A_s @ u - b_s), lambda_hard=np.zeros(len(hard)),
                        hard_residuals=hard_res)
