"""The safety filter: barrier -> rows -> conflict-aware QP, one call per control tick.

`SafetyFilter.step(x, u_ref, directions)` is the whole filter step the benchmarks time:
evaluate h_s at the robot position (shared.safety.cbf.robot_value: to the tolerance the row needs,
the samples' for the backup form), build the hard safety row for the model's relative
degree, add the perception rows when directions are given and the model has a heading,
and solve the QP. Baselines (shared.safety.safersplat) expose the same `step`.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np

from shared.params import Params
from shared.safety.backup_shield import shield
from shared.safety.barrier import BarrierValue
from shared.safety.cbf import MAX_BACKUP_ROWS, Row, robot_value, safety_terms, short_dot
from shared.safety.interfaces import Barrier, RelativeDegree2, RobotModel, Status
from shared.safety.perception_rows import Directions, perception_rows
from shared.safety.qp import ConflictAwareQP, QPResult

HARD_TOL = 1e-7  # residual tolerated on a further hard row (as the QP's FEAS_TOL)


def backup_rows_body(extra: Sequence[Row], m: int) -> dict[str, np.ndarray]:
    """The backup set's further rows (SafetyTerms.extra) as safety.terms fields:
    extra_A [K, m], extra_b [K], extra_h [K] (K = 0 when there are none)."""
    return {"extra_A": np.array([r.A for r in extra], dtype=np.float64).reshape(len(extra), m),
            "extra_b": np.array([r.b for r in extra], dtype=np.float64),
            "extra_h": np.array([r.h for r in extra], dtype=np.float64)}


def backup_rows_from_body(body: dict[str, Any], m: int) -> list[Row] | None:
    """The further hard rows of a safety.terms body (backup_rows_body); [] when it has none
    (another safety form), None when they are malformed: the caller brakes (never fails open).
    A row's b may be -inf (a row that cannot bind); +inf or NaN, or more than MAX_BACKUP_ROWS
    rows, is malformed."""
    if body.get("extra_A") is None and body.get("extra_b") is None:
        return []
    try:
        A = np.asarray(body["extra_A"], dtype=np.float64)
        b = np.asarray(body["extra_b"], dtype=np.float64)
        h = np.asarray(body.get("extra_h", np.full(len(b), math.nan)), dtype=np.float64)
    except (KeyError, TypeError, ValueError):
        return None
    k = b.shape[0] if b.ndim == 1 else -1
    if k < 0 or k > MAX_BACKUP_ROWS or A.shape != (k, m) or h.shape != (k,):
        return None
    if k == 0:  # most ticks: nothing to check
        return []
    if not np.isfinite(A).all() or np.isnan(b).any() or (b == np.inf).any():
        return None
    return [Row(A[i].copy(), float(b[i]), float(h[i])) for i in range(k)]


@dataclass
class FilterResult:
    u: np.ndarray  # [m] filtered input
    status: Status  # "ok" | "safety_infeasible" | "solver_failed"
    h: float  # the method's barrier value at x (h_s for AV@R)
    step_ms: float  # barrier + rows + QP
    info: dict[str, Any] = field(default_factory=dict)


def perception_rows_for(model: RobotModel, x: np.ndarray,  # x [n]
                        directions: Directions | None, params: Params) -> tuple[Row | None, Row | None]:
    """The perception rows (pi, eta) when asked for and possible: directions given, perception
    not "off", and the model has a heading; else (None, None)."""
    if directions is not None and params.perception != "off" and model.heading(x) is not None:
        return perception_rows(model, x, directions, params)
    return None, None


PERCEPTION_FADE_M = 0.1  # [m] a unicycle's perception rows fade out over this much h_s above h_margin


def perception_weights(model: RobotModel, h_s: float, params: Params) -> tuple[float, float] | None:
    """The slack weights (w_pi, w_eta) of this tick's perception rows; None: no rows this tick.

    A robot whose heading is its motion (position_relative_degree 1, the unicycle) cannot look one way and
    go another: near a wall the rows would hold the heading against the route while the safety row holds
    the motion, and it jams (issue 34: case23 side_door_behind at w = 0.1). So its weights fall linearly
    from params' at h_s >= h_margin + PERCEPTION_FADE_M to none at h_margin: the rows yield to the route
    where the safety row is about to bind. Robots that turn their camera freely (the drone) keep params'."""
    if model.position_relative_degree != 1:
        return params.w_pi, params.w_eta
    f = (h_s - params.h_margin) / PERCEPTION_FADE_M if math.isfinite(h_s) else 0.0
    if f <= 0.0:
        return None
    f = min(f, 1.0)
    return max(params.w_pi * f, 1e-6), max(params.w_eta * f, 1e-6)


def filter_input(model: RobotModel, qp: ConflictAwareQP,
                 x: np.ndarray,  # [n]
                 u_ref: np.ndarray,  # [m]
                 row_s: Row, params: Params,
                 directions: Directions | None = None,
                 hard: Sequence[Row] = ()) -> tuple[QPResult, Row | None, Row | None]:
    """Perception rows (when asked for and possible) + the QP, given the safety row and further
    hard rows (the backup set's other minima: SafetyTerms.extra; a fleet robot's pair rows go
    through shared.safety.fleet.fleet_filter).

    The QP is solved with the safety row alone first (closed form without perception rows); only
    when that answer breaks a further hard row is it solved again with all of them, which gives
    the same optimum (rows an optimum meets do not move it). More rows than the QP has room for
    (qp.max_hard) keep the most violated; should one still be broken, the robot brakes."""
    row_pi, row_eta = perception_rows_for(model, x, directions, params)
    weights = perception_weights(model, row_s.h, params) if row_pi is not None or row_eta is not None else None
    if weights is None:
        row_pi = row_eta = None
    w_pi, w_eta = weights or (params.w_pi, params.w_eta)
    lo, hi = model.u_bounds(params)
    # fail-safe when the safety row is unattainable: brake while moving; at rest, braking
    # does nothing, so push along grad h instead (the box input maximising A_s u)
    brake_u = model.brake(x, params)  # [m]
    brake = brake_u if any(abs(c) > 1e-9 for c in brake_u.tolist()) else None
    hard_pi = params.perception == "hard"
    res = qp.solve(u_ref, row_s, lo, hi, row_pi, row_eta, w_pi=w_pi, w_eta=w_eta,
                   q=params.q, hard_perception=hard_pi, brake=brake)
    if not hard or res.status != "ok":
        return res, row_pi, row_eta
    u_l = res.u.tolist()  # A u on floats, left to right (numpy's order for m <= 8: the same values)
    broken = [r for r in hard
              if math.isfinite(r.b) and short_dot(r.A.tolist(), u_l) < r.b - HARD_TOL * max(1.0, abs(r.b))]
    if not broken:
        return res, row_pi, row_eta
    rows = sorted(hard, key=lambda r: float(r.A @ res.u) - r.b)[:qp.max_hard]
    res = qp.solve(u_ref, row_s, lo, hi, row_pi, row_eta, w_pi=w_pi, w_eta=w_eta,
                   q=params.q, hard_perception=hard_pi, brake=brake, hard=rows, guess=res.u)
    if res.status == "ok" and any(float(r.A @ res.u) < r.b - HARD_TOL * max(1.0, abs(r.b)) for r in hard):
        u = np.clip(brake_u, lo, hi)  # a row the QP had no room for is broken: brake
        res = dataclasses.replace(res, u=u, status="safety_infeasible")
    return res, row_pi, row_eta


class StallRelease:
    """Releases the perception rows when progress stalls (issue 34: the unicycle's deadlock at w = 0.1,
    where the rows pull the heading, which is the motion, back at a wall the safety row holds it at).

    `use_rows(t, position, active)` -> False while released. Stalled: a goal active and less than
    `min_progress_m` moved over the last `window_s`. A release lasts `hold_s`, doubled at each further
    release in the same run (up to `max_hold_s`); the window restarts after one, so the robot gets
    `window_s` with the rows back before it can stall again. `just_released` is True on the call that
    started a release: a caller with a route replans then (a robot jammed at a wall by the rows stays
    jammed under its old route's tracker: case23 side_door_behind, the unicycle at w = 0.1). `released`
    is the last call's answer negated: while it holds, a unicycle's tracker rejoins its route
    (shared.planning.tracker.PathTracker.step(rejoin=True)): releasing the rows alone does not free a
    unicycle they left facing a wall (docs/design/perception.md, the unicycle paragraph).
    """

    def __init__(self, window_s: float = 2.0, min_progress_m: float = 0.2, hold_s: float = 4.0,
                 max_hold_s: float = 32.0) -> None:
        if not (window_s > 0 and min_progress_m > 0 and 0 < hold_s <= max_hold_s):
            raise ValueError(f"window_s, min_progress_m, hold_s, max_hold_s: expected positive values with "
                             f"hold_s <= max_hold_s, got {window_s}, {min_progress_m}, {hold_s}, {max_hold_s}")
        self.window_s, self.min_progress_m = float(window_s), float(min_progress_m)
        self.hold_s, self.max_hold_s = float(hold_s), float(max_hold_s)
        self._trace: list[tuple[float, np.ndarray]] = []
        self._until = -math.inf
        self.releases = 0
        self.just_released = self.released = False

    def reset(self) -> None:
        self._trace, self._until, self.releases = [], -math.inf, 0
        self.just_released = self.released = False

    def use_rows(self, t: float, position: np.ndarray, active: bool = True) -> bool:
        self.released = not self._use_rows(t, position, active)
        return not self.released

    def _use_rows(self, t: float, position: np.ndarray, active: bool) -> bool:
        p = np.asarray(position, dtype=np.float64).reshape(-1)[:3]
        self.just_released = False
        if not active or not np.isfinite(p).all() or not math.isfinite(t):
            self._trace = []
            return True
        if t < self._until:
            return False
        self._trace.append((t, p.copy()))
        while len(self._trace) > 1 and self._trace[1][0] <= t - self.window_s:
            self._trace.pop(0)
        t0, p0 = self._trace[0]
        if t - t0 >= self.window_s and float(np.linalg.norm(p - p0)) < self.min_progress_m:
            self._until = t + min(self.hold_s * 2.0 ** self.releases, self.max_hold_s)
            self.releases += 1
            self._trace = []
            self.just_released = True
            return False
        return True


class SafetyFilter:
    def __init__(self, model: RobotModel, barrier: Barrier, params: Params) -> None:
        self.model = model
        self.barrier = barrier
        self.params = params
        self.qp = ConflictAwareQP(model.m, max_hard=MAX_BACKUP_ROWS)

    def reset(self) -> None:
        """Forget the QP's warm start, so that a new run does not depend on the last one.

        Warm-started solves agree only to the solver tolerance, and a closed loop that
        chatters against a surface amplifies such differences into other trajectories.
        """
        self.qp = ConflictAwareQP(self.model.m, max_hard=MAX_BACKUP_ROWS)

    def step(self, x: np.ndarray, u_ref: np.ndarray,  # x [n], u_ref [m]
             directions: Directions | None = None,
             barrier_value: BarrierValue | None = None, dt: float | None = None) -> FilterResult:
        """One tick; barrier_value: h_s at the robot where the caller has it (default robot_value's);
        dt [s] (default 1 / control_hz) is how long u will be held: the backup form
        brakes instead of an input that would lower h_bk below min(h_bk, 0) by the next tick
        (shared.safety.backup_shield)."""
        t0 = time.perf_counter()
        prm = self.params
        bv = barrier_value if barrier_value is not None else robot_value(self.model, x, self.barrier, prm)
        t_bar = time.perf_counter()
        terms = safety_terms(self.model, x, self.barrier, prm, bv)
        row_s, psi1 = terms.row, terms.psi1
        res, row_pi, row_eta = filter_input(self.model, self.qp, x, u_ref, row_s, prm, directions, terms.extra)
        u, shielded, n_check = res.u, False, 0
        if terms.mode in ("backup", "hocbf", "recovery") and res.status == "ok":  # the backup form's modes
            tick = dt if dt is not None else 1.0 / prm.control_hz
            model2 = cast(RelativeDegree2, self.model)
            u, shielded, n_check = shield(model2, x, res.u, terms.h_bk, terms.h_cert, self.barrier, prm, tick)
        t1 = time.perf_counter()
        info = {
            "h_s": bv.h, "psi1": psi1, "grad_h": bv.grad, "rho_min": bv.rho_min,
            "n_evaluated": bv.n_evaluated, "error_bound": bv.error_bound,
            "h_pi": row_pi.h if row_pi else None, "h_eta": row_eta.h if row_eta else None,
            "qp": res, "barrier_ms": (t_bar - t0) * 1e3, "qp_ms": (t1 - t_bar) * 1e3,
            "row_s": row_s, "row_pi": row_pi, "row_eta": row_eta,
            "safety_mode": terms.mode, "h_bk": terms.h_bk, "backup_samples": terms.n_samples,
            "backup_rows": 1 + len(terms.extra), "shielded": shielded, "shield_checks": n_check,
        }
        return FilterResult(u, res.status, bv.h, (t1 - t0) * 1e3, info)
