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
stopping segment; docs/design/fleet.md states where that assumption holds (star topology, the site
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

Give-way (`give_way`, the liveness rule). The rows alone stop two robots that meet head-on
nose to nose, for good, and a sideways nudge (`yield_nominal`, right-hand traffic: the rule
before this one) only lets them creep past each other. So priority decides, by geometry
that cannot stall: robots are totally ordered by id (r0 first); a robot changes only its
*nominal* input, never a row: it gives way to moving robots of higher priority, and passes
robots at rest of any priority.

- A higher-priority neighbour j that moves (horizontal speed >= MOVING_MPS) owns a lane: the
  points within LANE_IN_M of the horizontal line through p_j along v_j, from BEHIND_M behind
  it to AHEAD_M ahead. A robot i in that lane, or one whose goal lies across or inside it
  (it would cross in front of j), gives way: its nominal target becomes the point abeam of
  where it is, at LANE_OUT_M (> LANE_IN_M) from j's line on the side it is on (its left of
  j's direction when it is on the line); one outside the lane that would cross it waits at
  that edge. Once out of the lane it holds there, or, when its goal lies behind j (a head-on
  meeting), moves along the lane's edge towards it, until j is more than BEHIND_M past.
- A neighbour j at rest (arrived, giving way itself, or pinned where it is) is a post: when it
  lies within LANE_IN_M of i's line to its goal and ahead of i, i's target becomes the point
  LANE_OUT_M beside j on the side away from j's offset (j on i's left when it is on the line),
  until that line clears j by LANE_IN_M (the hysteresis LANE_OUT_M - LANE_IN_M). This holds
  whatever j's priority: a lower robot that cannot leave a lane (a stone, a fault) is passed,
  not waited for. The sides agree: a lower robot on j's line steps to j's left, and j passes a
  post on its line on the right; off the line each moves away from the other.

Liveness (sketch). Assume open space (no map obstacle within LANE_OUT_M of the lanes and
targets used), fresh states (age < t_free), goals pairwise more than 2 LANE_OUT_M apart and
none within LANE_OUT_M of another robot's line, and start with every h_ij > 0. (1) The
highest-priority robot r0 waits for nobody: it passes beside a robot at rest on its line (a
post: one detour of bounded length each, the sides agreeing), and every other robot in its
lane leaves it within the sidestep time T_side (a lateral move of LANE_OUT_M from rest under u_max and
v_max, ~2.5 s with the defaults), and no robot enters it in front of r0. Outside the lane the
centres are at least LANE_IN_M apart across r0's line, and LANE_IN_M is chosen so that r0's
half-row n^T q' >= -gamma_s alpha_s(h)/2 is slack along a straight pass at that lateral
distance at any speed the PD nominal reaches (sqrt(2) v_max with its per-axis clip): with
d(L) = sqrt(L^2 + LANE_IN_M^2), min over L of gamma_s alpha_s(d - r_i - r_j - h_margin -
delta_j)/2 - |v| L / d > 0 (test_lane_keeps_the_passing_row_slack). So the QP
returns r0's nominal except during the at most T_side in which a yielder is still leaving,
when it is only slowed (the brake input meets every row, so the QP never has to stop it
for good). r0 reaches its goal by t_0 <= T_free(r0) + T_side + (number of posts) T_detour and is at
rest there from then on
(its PD holds it; a pair row at rest has no authority unless h < 0). (2) Induction: once
r0..r(k-1) are at rest at their goals, robot rk gives way only to posts, which it passes on
targets LANE_OUT_M beside them (finitely many posts, each passed once: its line to the goal
clears a passed post, which is then behind it), while every lower robot gives way to rk as
in (1). So rk arrives by t_k <= t_(k-1) + T_free(rk) + T_side + (number of posts) T_detour.
Every robot arrives in finite time; in practice the robots move in parallel (a robot holds
only while a higher one is within AHEAD_M and coming) and the bound is far from tight.
Safety is untouched: every row stays hard in the QP, and a failed solve brakes. Where the
assumptions fail (a target inside clutter that the map row blocks, a goal on another
robot's line, many robots in a small space) the rows still keep everyone apart; liveness
is then what the closed-loop tests show, not what is proven here.

The QP is the single robot's (`fleet_filter`: shared.safety.qp.ConflictAwareQP, built with
max_hard = MAX_PAIR_ROWS): min 1/2 |u - u_ref|^2 (+ the perception slacks' cost) s.t. every hard
row (the map's safety row and the pair rows), the perception rows relaxed, u in the box; if it
fails or a hard row is not met within FEAS_TOL the answer is the model's brake input, which meets
every row whose barrier is >= 0 (never u_ref).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from shared.params import Params
from shared.safety.cbf import NEG_SLOPE, Row, alpha_s
from shared.safety.dynamics import nominal_input
from shared.safety.filter import perception_rows_for
from shared.safety.interfaces import RelativeDegree2
from shared.safety.perception_rows import Directions
from shared.safety.qp import ConflictAwareQP, QPResult

MAX_PAIR_ROWS = 8  # the nearest neighbours get rows; the others are farther than WATCH_M
WATCH_M = 3.0  # [m] beyond this pair barrier no row is made (it cannot bind within a tick)
T_FREE_S = 0.25  # [s] a neighbour state older than this is held frozen (its robot brakes)
# the give-way rule (module docstring)
LANE_IN_M = 0.7  # [m] half-width of a higher-priority robot's lane (centre to centre)
LANE_OUT_M = 0.85  # [m] where a robot that gives way waits: beyond LANE_IN_M (hysteresis)
AHEAD_M = 2.5  # [m] how far ahead of a moving higher-priority robot its lane reaches
BEHIND_M = 0.3  # [m] a robot gives way until the other is this far past it
MOVING_MPS = 0.08  # [m/s] slower than this (horizontally) a robot is a post, not a lane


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
class GiveWay:
    """The nominal target of a robot that gives way, and to whom."""
    target: np.ndarray  # [3] where the robot's nominal input now takes it
    robot: str  # the higher-priority robot it gives way to
    kind: str  # "lane" (j moves: wait beside its lane) | "post" (j at rest: pass beside it)


def _unit_xy(v: np.ndarray) -> tuple[np.ndarray, float]:  # v [3] -> (unit [2], norm of v[:2])
    n = float(np.hypot(v[0], v[1]))
    return (np.asarray(v[:2], dtype=np.float64) / n if n > 1e-12 else np.zeros(2)), n


def give_way(position: np.ndarray,  # [3] this robot
             goal: np.ndarray | None,  # [3] its goal (None: no goal, it only leaves lanes)
             higher: list[tuple[str, np.ndarray, np.ndarray]],  # (id, p_j [3], v_j [3]) of higher-priority robots
             lower: list[tuple[str, np.ndarray, np.ndarray]] | None = None,  # the lower-priority ones
             lane_in: float = LANE_IN_M, lane_out: float = LANE_OUT_M, ahead: float = AHEAD_M,
             behind: float = BEHIND_M, moving: float = MOVING_MPS) -> GiveWay | None:
    """The give-way rule (module docstring): None when this robot owes no way, else the target
    for its nominal input. Of several conflicts the nearest robot's wins. Horizontal geometry;
    the target keeps this robot's height. A lower-priority robot at rest on the line to the
    goal is a post too (it may be pinned where it stands, by a stone or a fault); a moving one
    is never given way to."""
    p = np.asarray(position, dtype=np.float64)
    best: tuple[float, GiveWay] | None = None
    for (rid, pj, vj), is_higher in [(h, True) for h in higher] + [(lw, False) for lw in (lower or [])]:
        pj = np.asarray(pj, dtype=np.float64)
        d, speed = _unit_xy(np.asarray(vj, dtype=np.float64))
        dist = float(np.hypot(*(p[:2] - pj[:2])))
        if best is not None and dist >= best[0]:
            continue
        if not is_higher and speed >= moving:
            continue  # a lower robot that moves gives way itself
        target: np.ndarray | None = None
        if speed >= moving:  # j's lane: along d through p_j
            rel = p[:2] - pj[:2]
            s_along = float(rel @ d)
            if not (-behind < s_along < ahead):
                continue
            e_vec = rel - s_along * d
            e = float(np.linalg.norm(e_vec))
            side = e_vec / e if e > 1e-2 else np.array([-d[1], d[0]])  # on the line: j's left
            lat_goal = e if goal is None else float((np.asarray(goal[:2], dtype=np.float64) - pj[:2]) @ side)
            if e >= lane_in and lat_goal >= lane_in:
                continue  # outside the lane and staying on its side
            # out of the lane abeam of where it is; once out, along the lane's edge towards
            # the goal when that is behind j (a head-on pass), else hold (do not cross ahead)
            s_goal = s_along if goal is None else float((np.asarray(goal[:2], dtype=np.float64) - pj[:2]) @ d)
            s_target = s_goal if (e >= lane_in and s_goal < s_along) else s_along
            lat = lane_out if e >= lane_in else max(e, lane_out)  # outside: wait at the edge, not far off
            target = np.array([*(pj[:2] + s_target * d + lat * side), p[2]])
            kind = "lane"
        elif goal is not None:  # j at rest: a post on the line to the goal
            dg, dist_goal = _unit_xy(np.asarray(goal, dtype=np.float64) - p)
            if dist_goal < 1e-2:
                continue
            rel = pj[:2] - p[:2]
            s_along = float(rel @ dg)
            if not (0.0 < s_along < min(ahead, dist_goal + lane_in)):
                continue
            e_vec = rel - s_along * dg
            e = float(np.linalg.norm(e_vec))
            if e >= lane_in:
                continue
            side = -e_vec / e if e > 1e-2 else np.array([dg[1], -dg[0]])  # on the line: pass on the right
            target = np.array([*(pj[:2] + lane_out * side), p[2]])
            kind = "post"
        if target is not None:
            best = (dist, GiveWay(target, rid, kind))
    return None if best is None else best[1]


class PairTerms(NamedTuple):
    """The pair rows of a `safety.terms` body, checked (`rows_from_body`)."""
    rows: list[Row]
    normals: list[np.ndarray]  # [3] each
    hs: list[float]
    lower: list[bool]  # True: the other robot has priority
    positions: np.ndarray | None  # [K, 3] the other robots' positions (None: an older body)
    velocities: np.ndarray | None  # [K, 3]
    robots: list[str]


def rows_from_body(body: dict[str, object], m: int, max_rows: int = MAX_PAIR_ROWS) -> PairTerms | None:
    """The pair rows a `safety.terms` body carries (pair_A [K, m], pair_b [K], pair_h [K],
    pair_n [K, 3], pair_lower [K], and for the give-way rule pair_p [K, 3], pair_v [K, 3],
    pair_robots [K]), checked: None when absent; ValueError when malformed."""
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
    pos = vel = None
    names = body.get("pair_robots")
    robots = [str(r) for r in names] if isinstance(names, (list, tuple)) else [f"#{i}" for i in range(k)]
    if body.get("pair_p") is not None or body.get("pair_v") is not None:
        pos = np.asarray(body.get("pair_p"), dtype=np.float64)
        vel = np.asarray(body.get("pair_v"), dtype=np.float64)
        if pos.shape != (k, 3) or vel.shape != (k, 3) or not (np.isfinite(pos).all() and np.isfinite(vel).all()):
            raise ValueError(f"pair rows: pair_p and pair_v: expected finite [{k}, 3], got "
                             f"{list(pos.shape)} and {list(vel.shape)}")
        if len(robots) != k:
            raise ValueError(f"pair rows: pair_robots: expected {k} ids, got {len(robots)}")
    rows = [Row(A[i].copy(), float(b[i]), float(h[i])) for i in range(k)]
    return PairTerms(rows, [n[i].copy() for i in range(k)], [float(v) for v in h], [bool(v) for v in low],
                     pos, vel, robots)


def fleet_nominal(model: RelativeDegree2, x: np.ndarray,  # x [n]
                  u_ref: np.ndarray,  # [m]
                  pairs: PairTerms, params: Params, goal: np.ndarray | None = None,  # goal [3]
                  ) -> tuple[np.ndarray, GiveWay | None]:  # -> ([m], ...)
    """The nominal input with the give-way rule: u_ref, or the nominal controller towards the
    give-way target. Without the neighbours' states (an older terms body) the right-hand nudge
    `yield_nominal` of before is used instead."""
    if pairs.positions is None or pairs.velocities is None:
        return yield_nominal(u_ref, model.position(x), model.position_velocity(x), pairs.normals, pairs.hs,
                             pairs.lower, params), None
    states = [(pairs.robots[i], pairs.positions[i], pairs.velocities[i]) for i in range(len(pairs.rows))]
    higher = [st for st, low in zip(states, pairs.lower, strict=True) if low]
    lower = [st for st, low in zip(states, pairs.lower, strict=True) if not low]
    gw = give_way(np.asarray(model.position(x), dtype=np.float64), goal, higher, lower)
    if gw is None:
        return np.asarray(u_ref, dtype=np.float64), None
    return nominal_input(model, x, gw.target, params), gw


def fleet_filter(model: RelativeDegree2, qp: ConflictAwareQP, x: np.ndarray,  # x [n]
                 u_ref: np.ndarray,  # [m]
                 row_s: Row, pairs: PairTerms, params: Params, goal: np.ndarray | None = None,  # goal [3]
                 directions: Directions | None = None,
                 extra: Sequence[Row] = ()) -> tuple[QPResult, np.ndarray]:
    """One controller tick with pair rows: the give-way rule on the nominal input, then the one
    QP (shared.safety.qp.ConflictAwareQP, built with max_hard >= MAX_PAIR_ROWS + len(extra)): the
    map row, the backup set's further rows (`extra`, SafetyTerms.extra) and the pair rows hard,
    the perception rows soft when `directions` are given (as filter_input).
    The fail-safe is the model's brake input, also at rest (it meets every pair row whose
    barrier is >= 0). Returns (result, the nominal used [m])."""
    u_nom, _ = fleet_nominal(model, x, u_ref, pairs, params, goal)
    row_pi, row_eta = perception_rows_for(model, x, directions, params)
    lo, hi = model.u_bounds(params)
    res = qp.solve(u_nom, row_s, lo, hi, row_pi, row_eta, w_pi=params.w_pi, w_eta=params.w_eta, q=params.q,
                   hard_perception=params.perception == "hard", brake=model.brake(x, params),
                   hard=[*extra, *pairs.rows])
    return res, u_nom
