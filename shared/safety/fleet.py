"""Inter-robot barrier rows: the other robots of a fleet as moving spheres (issue 18).

Each robot i (double integrator or drone: relative degree 2, p'' = a_f + A u) knows the
other robots j from their published states (position p_j, velocity v_j, radius r_j, stamp):
a `Neighbour`. Braking at a = min(a_max, u_max_accel) against the velocity moves a robot
along its stopping segment

    q_i(f) = p_i + f w_i,   w_i = v_i |v_i| / (2 a),   f in [0, 1]

(the backup set of shared.safety.cbf.backup_row). The pair barrier is the distance between
the two stopping segments less both radii and the margins:

    h_ij = min_{f, g in [0, 1]} |q_i(f) - q_j(g)| - (r_i + r_j + m + delta_j)

delta_j (`staleness_margin`) covers j's unknown motion since its stamp: with |p_j''| <= abar
and the age tau, p_j moves by at most |v_j| tau + abar tau^2 / 2 and w_j (Lipschitz in v with
constant (|v_j| + abar tau) / a on that path) by at most (|v_j| + abar tau) abar tau / a, so
the true segment lies within delta_j(tau) of the stale one and the stale h_ij is a lower
bound on the true one. A neighbour whose state is older than `t_free` is held frozen
(delta_j(t_free)): the fleet's rule is that a robot whose safety input from the site is
older than `t_free` brakes (the controller's safety_max_age_s), and braking keeps it on its
stopping segment; docs/fleet.md states where that assumption holds (star topology, the site
safety service).

The row (envelope theorem at the closest pair (f*, g*), n the unit vector from q_j* to q_i*):

    d/dt h_ij = n^T q_i'(f*) - n^T q_j'(g*),   q_i'(f*) = v_i + f* J_i (a_f + A u),
    J_i = dw_i/dv_i = |v_i| / (2 a) (I + v_hat v_hat^T).

Responsibility is shared (reciprocal): robot i enforces its own half,

    n^T v_i + f* n^T J_i (a_f + A u) >= -gamma_s alpha_s(h_ij) / 2,

and counts on j to enforce its half (j's row, or j braking, below).

Braking meets the row. With u_b = -a v_hat (A u_b = v' for both models), J_i v_i' = -v_i,
so q_i'(f*) = (1 - f*) v_i and i's part is (1 - f*) n^T v_i. f* minimises the distance on
[0, 1] with g* fixed: inside (0, 1) n^T w_i = 0, at f* = 1 the factor is 0, at f* = 0
n^T w_i >= 0. In each case the part is >= 0 >= -gamma_s alpha_s(h)/2 for h >= 0. The linear
brake near rest (|v| < a tau_b) decelerates by k |v| <= a: q_i' = (1 - f* k |v| / a) v_i,
the same argument. So a robot that brakes never violates its half, whatever the other does
within its half; when both brake h_ij cannot decrease (both segments shrink to suffixes).
`tests/safety/test_fleet.py` checks the row against float64 finite differences and the
braking input against the row on random states.

At f* = 0 and rest the row has no authority (J_i = 0); when h_ij < 0 there (a neighbour came
too close) a recovery row n^T A u >= -2 k n^T v_i - k^2 h_ij (k = NEG_SLOPE) pushes i out.

Tie-break (`yield_nominal`): two robots head-on meet their rows by stopping nose to nose,
for good. Each robot adds a sideways acceleration to its nominal input, to its right (in the
horizontal plane) of the line to a neighbour ahead that is close, scaled by closeness; the
robot with the higher id also gives way (its approach component is cut). Right-hand traffic
breaks the symmetry of a head-on meeting; the priority breaks that of a crossing.

`FleetQP` solves  min 1/2 |u - u_ref|^2  s.t. every hard row (the map's safety row and the
pair rows), u in the box; if it fails or a row is not met within FEAS_TOL the answer is the
model's brake input, which meets every row whose barrier is >= 0 (never u_ref).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import proxsuite

from shared.params import Params
from shared.safety.cbf import NEG_SLOPE, Row, alpha_s
from shared.safety.interfaces import RelativeDegree2, Status

MAX_PAIR_ROWS = 8  # the nearest neighbours get rows; the others are farther than WATCH_M
WATCH_M = 3.0  # [m] beyond this pair barrier no row is made (it cannot bind within a tick)
T_FREE_S = 0.25  # [s] a neighbour state older than this is held frozen (its robot brakes)
FEAS_TOL = 1e-7


@dataclass(frozen=True)
class Neighbour:
    """Another robot as its published state says: where, how fast, how big, how old."""
    robot: str
    position: np.ndarray  # [3]
    velocity: np.ndarray  # [3]
    radius: float  # [m]
    age_s: float  # [s] now (when the row applies) minus the state's time
    accel_bound: float  # [m/s^2] bound on |p''| of that robot (sqrt(3) u_max for a box)


def accel_bound(params: Params) -> float:
    """|p''| <= sqrt(3) u_max_accel: the norm bound of the double integrator's (and drone's) box."""
    return math.sqrt(3.0) * params.u_max_accel


def braking_accel(params: Params) -> float:
    return min(params.a_max, params.u_max_accel)


def staleness_margin(speed: float, age_s: float, abar: float, a_brake: float) -> float:
    """delta(tau) [m]: how far any point of a robot's stopping segment can move in tau seconds
    (speed |v| at the stamp, |p''| <= abar, braking deceleration a_brake)."""
    tau = max(float(age_s), 0.0)
    return speed * tau + 0.5 * abar * tau * tau + (speed + abar * tau) * abar * tau / a_brake


def segment_closest(p: np.ndarray, d: np.ndarray,  # [3] segment p + f d, f in [0, 1]
                    q: np.ndarray, e: np.ndarray,  # [3] segment q + g e, g in [0, 1]
                    ) -> tuple[float, float]:
    """(f*, g*) of the closest pair of points of two segments (Ericson, Real-Time Collision
    Detection, 5.1.9; degenerate segments handled)."""
    r = p - q
    a, ee, f_ = float(d @ d), float(e @ e), float(e @ r)
    eps = 1e-15
    if a <= eps and ee <= eps:
        return 0.0, 0.0
    if a <= eps:
        return 0.0, min(max(f_ / ee, 0.0), 1.0)
    c = float(d @ r)
    if ee <= eps:
        return min(max(-c / a, 0.0), 1.0), 0.0
    b = float(d @ e)
    den = a * ee - b * b
    s = min(max((b * f_ - c * ee) / den, 0.0), 1.0) if den > eps * a * ee else 0.0
    t = (b * s + f_) / ee
    if t < 0.0:
        t, s = 0.0, min(max(-c / a, 0.0), 1.0)
    elif t > 1.0:
        t, s = 1.0, min(max((b - c) / a, 0.0), 1.0)
    return s, t


@dataclass(frozen=True)
class PairRow:
    row: Row  # A u >= b, row.h = h_ij
    normal: np.ndarray  # [3] unit, from the neighbour's closest point to ours
    f_star: float
    g_star: float
    margin: float  # delta_j [m]
    mode: str  # "backup" | "recovery" | "frozen"
    robot: str


def pair_row(model: RelativeDegree2, x: np.ndarray,  # x [n]
             radius: float, nb: Neighbour, params: Params, t_free: float = T_FREE_S) -> PairRow:
    """The half-responsibility row of robot x against neighbour nb (module docstring)."""
    a = braking_accel(params)
    p = np.asarray(model.position(x), dtype=np.float64)
    v = np.asarray(model.position_velocity(x), dtype=np.float64)
    a_f, A_acc = model.position_accel(x)
    speed = float(np.linalg.norm(v))
    w = v * speed / (2.0 * a)
    frozen = nb.age_s > t_free
    vj = np.asarray(nb.velocity, dtype=np.float64)
    sj = float(np.linalg.norm(vj))
    wj = vj * sj / (2.0 * a)
    delta = staleness_margin(sj, min(nb.age_s, t_free), nb.accel_bound, a)
    f, g = segment_closest(p, w, np.asarray(nb.position, dtype=np.float64), wj)
    diff = p + f * w - (nb.position + g * wj)
    dist = float(np.linalg.norm(diff))
    if dist > 1e-9:
        n = diff / dist
    else:  # the segments touch: push apart along the centres, else sideways
        c = p - nb.position
        cn = float(np.linalg.norm(c))
        n = c / cn if cn > 1e-9 else np.array([0.0, 1.0, 0.0])
    h = dist - (radius + nb.radius + params.h_margin + delta)
    if speed > 1e-9 and f > 0.0:
        vhat = v / speed
        J = f * speed / (2.0 * a) * (np.eye(3) + np.outer(vhat, vhat))
        nJ = n @ J
        rhs = -float(n @ v) - float(nJ @ a_f) - 0.5 * params.gamma_s * alpha_s(h, params.a_max, params.alpha_h0)
        row = Row(nJ @ A_acc, rhs, h)
        mode = "frozen" if frozen else "backup"
    else:
        # h is least at the robot itself: d/dt h = n^T v needs no input while h >= 0 (n^T v >= 0
        # there, or rest); inside the margin push out, critically damped
        if h >= 0.0:
            row = Row(np.zeros(A_acc.shape[1]), -math.inf, h)
        else:
            k = NEG_SLOPE
            row = Row(n @ A_acc, float(-2.0 * k * (n @ v) - k * k * h - n @ a_f), h)
        mode = "recovery" if h < 0.0 else ("frozen" if frozen else "backup")
    return PairRow(row, n, f, g, delta, mode, nb.robot)


def pair_rows(model: RelativeDegree2, x: np.ndarray,  # x [n]
              radius: float, neighbours: list[Neighbour], params: Params,
              t_free: float = T_FREE_S, watch_m: float = WATCH_M,
              max_rows: int = MAX_PAIR_ROWS) -> list[PairRow]:
    """Rows for the neighbours whose pair barrier is below watch_m, the lowest max_rows."""
    p = np.asarray(model.position(x), dtype=np.float64)
    out: list[PairRow] = []
    for nb in neighbours:
        if float(np.linalg.norm(p - nb.position)) - radius - nb.radius > watch_m + 4.0:
            continue  # far: not even its stopping segment (<= v^2/(2a)) can bring it near
        pr = pair_row(model, x, radius, nb, params, t_free)
        if pr.row.h <= watch_m:
            out.append(pr)
    out.sort(key=lambda r: r.row.h)
    return out[:max_rows]


def yield_nominal(u_ref: np.ndarray,  # [m] nominal input (the first three entries: p'')
                  x_position: np.ndarray,  # [3]
                  x_velocity: np.ndarray,  # [3]
                  normals: list[np.ndarray], hs: list[float], lower_priority: list[bool],
                  params: Params, near_m: float = 1.5, gain: float = 0.6) -> np.ndarray:  # -> [m]
    """u_ref with the right-hand rule and the priority rule (module docstring).

    For each neighbour whose pair barrier h < near_m and that lies ahead (the direction of
    motion, or of u_ref at rest, has a positive part towards it): a sideways acceleration of
    gain * u_max * (1 - h/near_m) to the right of the line to it (horizontal plane); when this
    robot has the lower priority its component towards the neighbour is removed as well."""
    u = np.array(u_ref, dtype=np.float64)
    ahead_dir = np.asarray(x_velocity, dtype=np.float64)
    if float(np.linalg.norm(ahead_dir[:2])) < 0.05:
        ahead_dir = u[:3]
    for n, h, lower in zip(normals, hs, lower_priority, strict=True):
        if h >= near_m:
            continue
        to_nb = -np.asarray(n, dtype=np.float64)  # n points from the neighbour to us
        if float(ahead_dir[:2] @ to_nb[:2]) <= 0.0:
            continue  # behind or beside: nothing to yield to
        t = np.array([to_nb[0], to_nb[1], 0.0])
        tn = float(np.linalg.norm(t))
        if tn < 1e-9:
            continue
        t /= tn
        right = np.array([t[1], -t[0], 0.0])
        scale = gain * params.u_max_accel * min(1.0, max(0.0, 1.0 - h / near_m))
        u[:3] += scale * right
        if lower:
            toward = float(u[:3] @ t)
            if toward > 0.0:
                u[:3] -= toward * t
    lim = params.u_max_accel
    u[:3] = np.clip(u[:3], -lim, lim)
    return u


@dataclass(frozen=True)
class FleetQPResult:
    u: np.ndarray  # [m]
    status: Status
    residuals: np.ndarray  # [K] A_k u - b_k (>= 0 when met)
    solve_ms: float


class FleetQP:
    """min 1/2 |u - u_ref|^2  s.t.  A_k u >= b_k (k < K, all hard), lo <= u <= hi."""

    def __init__(self, m: int, max_rows: int = 1 + MAX_PAIR_ROWS, eps_abs: float = 1e-9) -> None:
        self.m, self.k = m, max_rows
        self._qp = proxsuite.proxqp.dense.QP(m, 0, max_rows, True)
        s = self._qp.settings
        s.eps_abs, s.eps_rel, s.max_iter, s.verbose = eps_abs, 0.0, 200, False
        self.n_failed = 0

    def solve(self, u_ref: np.ndarray, rows: list[Row],  # u_ref [m]
              lo: np.ndarray, hi: np.ndarray, brake: np.ndarray) -> FleetQPResult:  # lo, hi, brake [m]
        t0 = time.perf_counter()
        m = self.m
        if len(rows) > self.k:
            raise ValueError(f"rows: at most {self.k}, got {len(rows)}")
        C = np.zeros((self.k, m))
        lb = np.full(self.k, -np.inf)
        for i, r in enumerate(rows):
            if math.isfinite(r.b):
                C[i] = r.A
                lb[i] = r.b
        active = np.isfinite(lb)
        ub = np.full(self.k, np.inf)
        self._qp.init(np.eye(m), -np.asarray(u_ref, dtype=np.float64), None, None, C, lb, ub, lo, hi)
        self._qp.solve()
        res = self._qp.results
        u = np.array(res.x)
        ok = res.info.status == proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED and np.isfinite(u).all()
        resid = C[active] @ u - lb[active] if ok else np.full(int(active.sum()), -np.inf)
        if ok and (resid >= -FEAS_TOL * np.maximum(1.0, np.abs(lb[active]))).all():
            return FleetQPResult(np.clip(u, lo, hi), "ok", resid, (time.perf_counter() - t0) * 1e3)
        self.n_failed += 1
        ub_ = np.clip(brake, lo, hi)
        return FleetQPResult(ub_, "safety_infeasible", C[active] @ ub_ - lb[active], (time.perf_counter() - t0) * 1e3)


def rows_from_body(body: dict[str, object], m: int, max_rows: int = MAX_PAIR_ROWS
                   ) -> tuple[list[Row], list[np.ndarray], list[float], list[bool]] | None:
    """The pair rows a `safety.terms` body carries (pair_A [K, m], pair_b [K], pair_h [K],
    pair_n [K, 3], pair_lower [K]), checked: None when absent; ValueError when malformed."""
    if body.get("pair_A") is None:
        return None
    A = np.asarray(body["pair_A"], dtype=np.float64)
    b = np.asarray(body.get("pair_b"), dtype=np.float64)
    h = np.asarray(body.get("pair_h"), dtype=np.float64)
    n = np.asarray(body.get("pair_n"), dtype=np.float64)
    low = body.get("pair_lower")
    k = A.shape[0] if A.ndim == 2 else -1
    if (k < 0 or k > max_rows or A.shape != (k, m) or b.shape != (k,) or h.shape != (k,) or n.shape != (k, 3)
            or not isinstance(low, (list, tuple)) or len(low) != k):
        raise ValueError(f"pair rows: expected K <= {max_rows} rows of {m}, got A {list(A.shape)}")
    if not (np.isfinite(A).all() and np.isfinite(h).all() and np.isfinite(n).all()) or np.isnan(b).any():
        raise ValueError("pair rows: non-finite entries")
    rows = [Row(A[i].copy(), float(b[i]), float(h[i])) for i in range(k)]
    return rows, [n[i].copy() for i in range(k)], [float(v) for v in h], [bool(v) for v in low]


def fleet_filter(model: RelativeDegree2, qp: FleetQP, x: np.ndarray,  # x [n]
                 u_ref: np.ndarray,  # [m]
                 row_s: Row, pairs: tuple[list[Row], list[np.ndarray], list[float], list[bool]],
                 params: Params) -> tuple[FleetQPResult, np.ndarray]:
    """One controller tick with pair rows: the tie-break on u_ref, then the map row and the pair
    rows together in FleetQP. Returns (result, the nominal input used [m])."""
    rows, normals, hs, lower = pairs
    u_nom = yield_nominal(u_ref, model.position(x), model.position_velocity(x), normals, hs, lower, params)
    lo, hi = model.u_bounds(params)
    return qp.solve(u_nom, [row_s, *rows], lo, hi, model.brake(x, params)), u_nom
