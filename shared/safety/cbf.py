"""Barrier rows  A u (+ delta) >= b  for the conflict-aware QP (paper eq. 2, 16, 19-21).

Safety, relative degree 1 (unicycle):
    h' = grad h^T (b + B u) >= -gamma_s alpha_s(h)
Safety, relative degree 2 (double integrator), params.safety_form:
    "backup" (default; backup_row): h_bk = min of h over the straight stopping segment that
        braking at a_max would trace, p + f v|v|/(2 a), f in [0, 1]; relative degree 1 in u,
        and braking always meets its row (no |grad h| <= 1 or convexity assumption); inside
        the margin (h < h_margin) the HOCBF row below pushes the robot out (recovery)
    "hocbf" (the paper's HOCBF, exact derivative), psi_1 = grad h^T p' + alpha_s(h):
        grad h^T A u >= -p'^T hess h p' - grad h^T a - alpha_s'(h) grad h^T p' - gamma_s alpha_s(psi_1)
    "hocbf_printed": the same without alpha_s'(h) grad h^T p' (the paper's eq. 19 drops it)
    "braking": h_b = h - |p'|^2 / (2 a_max) has relative degree 1 and braking always meets
        its row (braking_row); it limits speed, not only approach speed
The perception rows (any model with a heading) are in shared.safety.perception_rows.

alpha_s(h) = sqrt(2 a_max h) is the braking-distance class-K function; its slope is
infinite at h = 0 and it is undefined for h < 0. We use the shifted form
    alpha_s(h) = sqrt(2 a (h + h0)) - sqrt(2 a h0)   for h >= 0,
    alpha_s(h) = NEG_SLOPE h  (1/s)                   for h < 0,
which is strictly increasing and Lipschitz, alpha_s(0) = 0, with slope bounded by
sqrt(a / (2 h0)), and tends to sqrt(2 a h) as h0 -> 0. h0 (default 5 cm) keeps
alpha_s'(0) dt well below 1 at the control rates used (a steeper alpha overshoots between
samples). On h < 0 a steep slope (say alpha'(0) with h0 = 1 mm, ~30/s) asks for
accelerations the box cannot give, and a shallow one (1/s) lets the robot drift deep
before it recovers; 5/s was the best of those tried on the Case I scenes.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import cast

import numpy as np

from shared.params import SAFETY_FORMS, Params
from shared.safety.backup_segment import (
    SAMPLE_FLOOR,
    SAMPLE_TOL,
    certified_samples,
    local_minima,
    sample_value,
    sampler_of,
    vertex,
)
from shared.safety.barrier import BarrierValue
from shared.safety.interfaces import Barrier, RelativeDegree1, RelativeDegree2, RobotModel
from shared.safety.lipschitz import lipschitz_of

NEG_SLOPE = 5.0  # [1/s] alpha_s on h < 0: a recovery rate the input box can meet


def alpha_s(h: float, a_max: float, h0: float) -> float:
    if h >= 0.0:
        return math.sqrt(2.0 * a_max * (h + h0)) - math.sqrt(2.0 * a_max * h0)
    return NEG_SLOPE * h


def alpha_s_prime(h: float, a_max: float, h0: float) -> float:
    if h >= 0.0:
        return math.sqrt(2.0 * a_max) / (2.0 * math.sqrt(h + h0))
    return NEG_SLOPE


@dataclass(frozen=True)
class Row:
    """A u + (slack) >= b, with the barrier value h the row protects."""
    A: np.ndarray  # [m]
    b: float
    h: float


def first_order_row(model: RelativeDegree1, x: np.ndarray,  # x [n]
                    bv: BarrierValue, params: Params) -> tuple[Row, float]:
    """The safety row of a relative-degree-1 model (every form: the input acts on p'):
    h' = grad h^T (b + B u) >= -gamma_s alpha_s(h), and h = h_s - h_margin."""
    g = bv.grad
    h = bv.h - params.h_margin
    b_f, B = model.position_rate(x)
    return Row(g @ B, float(-g @ b_f - params.gamma_s * alpha_s(h, params.a_max, params.alpha_h0)), bv.h), h


def hocbf_row(model: RelativeDegree2, x: np.ndarray,  # x [n]
              bv: BarrierValue, params: Params, exact: bool = True) -> tuple[Row, float]:
    """The HOCBF row on h = h_s - h_margin and psi_1 (module docstring); exact=False drops the
    alpha_s'(h) grad h^T p' term, as the paper's printed eq. 19 does."""
    a, h0, gam = params.a_max, params.alpha_h0, params.gamma_s
    g = bv.grad.tolist()
    h = bv.h - params.h_margin
    pdot = model.position_velocity(x).tolist()
    a_f, A = model.position_accel(x)
    # 3-vector maths on Python floats, each sum in numpy's order: the numpy form's values, bitwise
    lf_h = short_dot(g, pdot)
    psi1 = lf_h + alpha_s(h, a, h0)
    curv = short_dot(_vec_mat(pdot, bv.hess.tolist()), pdot)  # pdot^T hess h pdot
    b = -curv - short_dot(g, a_f.tolist()) - gam * alpha_s(psi1, a, h0)
    if exact:
        b -= alpha_s_prime(h, a, h0) * lf_h
    return Row(np.array(_vec_mat(g, A.tolist())), b, bv.h), psi1


def _vec_mat(v: Sequence[float], M: list[list[float]]) -> list[float]:
    """v^T M for a short v [k] and M [k, m], each sum left to right (as numpy's v @ M here)."""
    return [short_dot(v, col) for col in zip(*M, strict=True)]


def safety_row(model: RobotModel, x: np.ndarray,  # x [n]
               bv: BarrierValue, params: Params, form: str | None = None) -> tuple[Row, float]:
    """The hard safety row and psi_1 (= h - h_margin for relative degree 1) from h_s at the
    robot alone: the form's `row` (SAFETY_FORMS; `form` overrides params.safety_form; "backup",
    which needs the barrier along the stopping segment, gives its HOCBF row here: `safety_terms`
    gives the backup row).

    The row protects h = h_s - h_margin: the continuous-time condition holds between
    samples only up to O(dt^2), and the margin keeps that error on the safe side of h_s = 0.
    """
    if model.position_relative_degree == 1:
        return first_order_row(cast(RelativeDegree1, model), x, bv, params)
    return safety_form(params.safety_form if form is None else form).row(cast(RelativeDegree2, model), x, bv, params)


@dataclass(frozen=True)
class SafetyTerms:
    """The safety row of one state and what it was made from."""
    row: Row
    psi1: float  # the row's protected value: h_bk (backup), psi_1 (HOCBF), h_b (braking), h (1st order)
    bv: BarrierValue  # h_s at the robot
    mode: str  # "backup" | "recovery" | the form used
    h_bk: float  # backup value (min h over the stopping segment) - h_margin; nan if not backup
    n_samples: int  # barrier evaluations on the stopping segment
    f_star: float = math.nan  # where on the segment h is least (0: at the robot, 1: where it stops)
    extra: tuple[Row, ...] = ()  # further hard rows (backup: the other minima of the segment, f = 1)
    h_cert: float = math.nan  # backup: certified lower bound of the true min of h_s - h_margin on the segment


# ---------------------------------------------------------------------------- backup CBF

BACKUP_DS = 0.25  # [m] first spacing of the samples on the stopping segment (refined: backup_segment)
BACKUP_MAX_SAMPLES = 2000  # sample budget per tick; beyond it the row takes the certified lower bound
BACKUP_TOL = 0.002  # [m] the certified minimum is at most this (+ BACKUP_SLACK of h_bk) below the sampled one
BACKUP_SLACK = 0.5  # share of the sampled h_bk the certificate may lose (h_bk >= 0 keeps the true one >= -TOL)
BACKUP_SKIP = 0.05  # [m] intervals certified above h_margin + this are left unrefined
BACKUP_BAND = 0.05  # [m] rows at every local minimum within this of the lowest
MAX_BACKUP_ROWS = 6  # rows of the backup set: the lowest minima (and f = 1 always)
STATIONARY_SLOPE = 0.05  # |n . vhat| below which a row's point counts as a stationary point of h


def stopping_distance(speed: float, a: float) -> float:
    return speed * speed / (2.0 * a)


def _point_row(model: RelativeDegree2, accel: tuple[np.ndarray, np.ndarray], f: float, val: BarrierValue,
               h_value: float, speed: float, vhat: tuple[float, float, float], a: float, params: Params,
               primary: bool) -> Row:
    """The row d/dt h_s(q(f)) >= -gamma_s alpha_s(h_value - h_margin), f held, and relaxed to what
    braking gives when q(f) is a stationary point of h on the segment or its end (there the
    exact value is invariant under braking: docs/design/maths.md). The primary row (the lowest
    point) is relaxed only while h_value >= h_margin: below it asks for recovery, and the QP
    brakes when that cannot be met; the further rows are relaxed there too, so that they never
    stand in the way of the primary row's recovery.

    accel = model.position_accel(x) (a_f [3], A [3, m]); vhat as 3 floats. The 3-vector maths is on
    Python floats (a few numpy calls per row cost more than the sums): each sum is taken in numpy's
    order for these lengths, so the row is the same, bitwise, as the numpy form
    (tests/safety/test_filter_fast_paths.py)."""
    a_f, A_acc = accel
    n0, n1, n2 = val.grad.tolist()
    w0, w1, w2 = vhat
    n_v = n0 * w0 + n1 * w1 + n2 * w2
    k = f * speed / (2.0 * a)
    j0, j1, j2 = k * (n0 + n_v * w0), k * (n1 + n_v * w1), k * (n2 + n_v * w2)  # n^T J, J = f|v|/(2a) (I + vhat vhat^T)
    alpha = alpha_s(h_value - params.h_margin, params.a_max, params.alpha_h0)
    A_rows = A_acc.tolist()
    A_row = [j0 * c0 + j1 * c1 + j2 * c2 for c0, c1, c2 in zip(*A_rows, strict=True)]
    f0, f1, f2 = a_f.tolist()
    b = -speed * n_v - (j0 * f0 + j1 * f1 + j2 * f2) - params.gamma_s * alpha
    if (alpha >= 0.0 or not primary) and (f >= 1.0 or abs(n_v) <= STATIONARY_SLOPE):
        want = (-a * w0 - f0, -a * w1 - f1, -a * w2 - f2)  # the backup input: p'' = -a vhat
        if model.accel_rows_orthonormal:  # A A^T = I: u = A^T want meets it exactly
            u_b = [want[0] * c0 + want[1] * c1 + want[2] * c2 for c0, c1, c2 in zip(*A_rows, strict=True)]
            b = min(b, short_dot(A_row, u_b))
        else:
            u_arr = np.linalg.lstsq(A_acc, np.array(want), rcond=None)[0]
            if np.allclose(A_acc @ u_arr, want, atol=1e-9):
                b = min(b, float(np.array(A_row) @ u_arr))
    return Row(np.array(A_row), float(b), val.h)


def short_dot(a: Sequence[float], b: Sequence[float]) -> float:
    """sum_i a_i b_i over short vectors (3-vectors, inputs of m <= 8), left to right: numpy's order for
    these lengths, so float(np.dot(a, b)) bitwise (tests/safety/test_filter_fast_paths.py), without
    numpy's per-call cost."""
    out = a[0] * b[0]
    for i in range(1, len(a)):
        out += a[i] * b[i]
    return out


def _first_sample(barrier: Barrier, bv: BarrierValue) -> float:
    """The robot's h as certified_samples' first sample, which it lowers by the samples' err (h - err <= h_s):
    robot_value's and evaluate's as they are (their error bound is within err), a coarser one lowered; a
    barrier without loose samples: as it is (certified_samples takes its values as exact, as evaluate's)."""
    sample = sampler_of(barrier)
    if sample is None:
        return bv.h
    _, floor, scale = sample(SAMPLE_TOL, SAMPLE_FLOOR)
    return bv.h if bv.error_bound <= scale * max(abs(bv.h), floor) else bv.h - bv.error_bound


def backup_row(model: RelativeDegree2, x: np.ndarray,  # x [n]
               barrier: Barrier, bv: BarrierValue, params: Params) -> SafetyTerms:
    """Backup-set CBF with braking as the backup policy (double integrator).

    Braking at a = min(a_max, u_max_accel) against v, u_b = -a v/|v|, moves the robot along
    the straight segment q(f) = p + f v|v|/(2a), f in [0, 1], and stops at its end. Let
        h_bk(x) = min_f h_s(q(f)) - h_margin.
    Under braking the remaining segment is a suffix of the current one (its points fixed in
    space), so every local minimum of h on it keeps its value, and so does the end:
    d/dt h_s(q(f)) = (1 - f) n^T v, 0 at f = 1 and at a stationary point. One row per local
    minimum within BACKUP_BAND of the lowest, and one at f = 1 always (the row's point q(f*)
    with f* held, n = grad h_s(q*)):
        d/dt h_s(q*) = n^T v + n^T J (a_f + A u),   J = f* |v|/(2a) (I + v v^T/|v|^2).
    The lowest is the primary row, the others `extra` hard rows. The samples are certified
    between them by the map's gradient bound (shared.safety.backup_segment, .lipschitz): the true minimum is at
    most BACKUP_TOL below the sampled one (or above h_margin + BACKUP_SKIP).
    """
    a = min(params.a_max, params.u_max_accel)
    m = params.h_margin
    p = model.position(x)
    v = model.position_velocity(x)
    accel = model.position_accel(x)
    speed = math.sqrt(float(v.dot(v)))  # = np.linalg.norm(v), bitwise
    d = stopping_distance(speed, a)
    if speed < 1e-9 or d < 1e-6:
        h = bv.h - m
        rest_row = Row(np.zeros(len(accel[1][0])), -params.gamma_s * alpha_s(h, params.a_max, params.alpha_h0), bv.h)
        return SafetyTerms(rest_row, h, bv, "backup", h, 0, 0.0, (), h - bv.error_bound)
    vhat = v / speed
    vhat3 = cast(tuple[float, float, float], tuple(vhat.tolist()))
    # the end and the minima at the samples' tolerance (h - err <= h_s <= h): the rows need their gradient,
    # every certified value below takes the lower value (as the samples')
    h_end, err_end = sample_value(barrier, p + vhat * d)
    low_end = h_end.h - err_end  # <= h_s at the end
    n_eval = 1
    points: list[tuple[float, BarrierValue, float]] = [(1.0, h_end, h_end.h)]  # (f, value there, h it protects)
    lip = lipschitz_of(barrier)  # |grad h_s| <= lip(level) where h_s >= level, from the map (shared.safety.lipschitz)
    # proves h_s >= it on the segment when >= m + skip; from the lower values at both ends (bv: robot_value's,
    # at the samples' tolerance for this form: h - error_bound <= h_s)
    h_cert = (bv.h - bv.error_bound + low_end - lip(m + BACKUP_SKIP) * d) / 2.0
    if h_cert < m + BACKUP_SKIP:
        seg = certified_samples(barrier, p, vhat, d, _first_sample(barrier, bv), h_end.h, m, lip, BACKUP_TOL,
                                BACKUP_SKIP, BACKUP_DS, BACKUP_MAX_SAMPLES, BACKUP_SLACK, grid=True)
        n_eval += seg.n_eval
        fs, hs = seg.fs, seg.hs
        h_cert = seg.lower_bound
        last = len(fs) - 1
        for i in local_minima(hs, BACKUP_BAND, MAX_BACKUP_ROWS):
            if i == last:
                continue
            if i == 0:
                # h falls at f = 0 (slope d n.v/|v|) but the next sample is higher: the minimum lies
                # between; a parabola through h(0), its slope and h(f_1) places it
                slope = d * float(bv.grad @ vhat)
                if slope >= 0.0:
                    points.append((0.0, bv, bv.h))
                    continue
                f1 = fs[1]
                curv = (hs[1] - hs[0] - slope * f1) / (f1 * f1)
                f_star = min(-slope / (2.0 * curv), f1) if curv > 1e-15 else f1
            else:
                f_star = vertex(fs, hs, i)
            cand = sample_value(barrier, p + vhat * (f_star * d))[0]
            n_eval += 1
            if cand.h > hs[i] and i > 0:
                f_star, cand = float(fs[i]), sample_value(barrier, p + vhat * (fs[i] * d))[0]
                n_eval += 1
            points.append((f_star, cand, cand.h))
        if not seg.certified:  # the budget ran out: the lowest point carries the certified bound
            j = min(range(len(points)), key=lambda k: points[k][2])
            points[j] = (points[j][0], points[j][1], min(points[j][2], seg.lower_bound))
    elif bv.h < h_end.h:
        points.append((0.0, bv, bv.h))
    points.sort(key=lambda t: t[2])
    f0, _, h0 = points[0]
    rows = [_point_row(model, accel, f, val, hv, speed, vhat3, a, params, k == 0)
            for k, (f, val, hv) in enumerate(points)]
    extra = tuple(r for (f, _, _), r in zip(points[1:], rows[1:]) if f > 0.0)  # f = 0: no authority
    h_bk = h0 - m
    return SafetyTerms(rows[0], h_bk, bv, "backup", h_bk, n_eval, f0, extra, min(h_cert, h0, low_end) - m)


REST_SPEED = 1e-3  # [m/s] below this the braking row has no authority (A -> 0): use the HOCBF


def braking_row(bv: BarrierValue,
                v: np.ndarray,  # [3] p'
                a_f: np.ndarray,  # [3] drift of p''
                A: np.ndarray,  # [3, m] input matrix of p''
                params: Params) -> tuple[Row, float] | None:
    """Braking-distance barrier h_b = h - |v|^2 / (2 a_max), relative degree 1 in u.

    h_b >= 0 says the robot can stop, braking at a_max, within its clearance h in ANY
    direction, so tangential speed is limited too. The HOCBF limits only the approach speed
    grad h^T v, and sliding along a surface into a concave corner of the soft-min then asks
    for more than the input box gives (docs/experiments/case1/README.md). With v' = a + A u the row is
        grad h^T v - v^T (a + A u) / a_max >= -gamma_s alpha_s(h_b).
    Braking, u = -a_max v/|v| (A = I), gives h_b' = grad h^T v + |v| >= 0 whenever
    |grad h| <= 1, so for h_b >= 0 the row is feasible within the box when
    a_max <= u_max_accel. Returns None near rest with h < 0, where the row has no
    authority (A -> 0): the HOCBF row pushes the robot out instead.
    """
    a, h0, gam = params.a_max, params.alpha_h0, params.gamma_s
    h = bv.h - params.h_margin
    speed2 = float(v @ v)
    if speed2 < REST_SPEED ** 2 and h < 0.0:
        return None
    h_b = h - speed2 / (2.0 * a)
    b = -float(bv.grad @ v) + float(v @ a_f) / a - gam * alpha_s(h_b, a, h0)
    return Row(-(v @ A) / a, b, bv.h), h_b


# ---------------------------------------------------------------------------- the safety forms
# params.safety_form names one of these: the row of a relative-degree-2 model (a relative-degree-1
# model has the first-order row whatever the form). Adding a form is one `SafetyForm` here and its
# name in shared.params.SAFETY_FORMS (CONTRIBUTING.md, "Adding a safety row").

RowFn = Callable[[RelativeDegree2, np.ndarray, BarrierValue, Params], tuple[Row, float]]
"""(model, x [n], h_s at the robot, params) -> (row, the value it protects)."""
TermsFn = Callable[[RelativeDegree2, np.ndarray, Barrier, BarrierValue, Params], SafetyTerms]
"""(model, x [n], barrier, h_s at the robot, params) -> the row with what it was made from."""


@dataclass(frozen=True)
class SafetyForm:
    """One safety form: its row from h_s at the robot (`row`), and its terms (`terms`: the row the
    filter and the safety services use, which may read the barrier elsewhere, as backup does)."""
    name: str
    row: RowFn
    terms: TermsFn
    # h_s at the robot at the samples' tolerance (robot_value): the form's certificate takes its lower value,
    # h - error_bound, as it takes the samples'; False: evaluate's 1e-9 (a row from h_s at the robot alone)
    loose_at_robot: bool = False


def _hocbf(model: RelativeDegree2, x: np.ndarray, bv: BarrierValue, params: Params) -> tuple[Row, float]:
    return hocbf_row(model, x, bv, params, exact=True)


def _hocbf_printed(model: RelativeDegree2, x: np.ndarray, bv: BarrierValue, params: Params) -> tuple[Row, float]:
    return hocbf_row(model, x, bv, params, exact=False)


def _braking(model: RelativeDegree2, x: np.ndarray, bv: BarrierValue, params: Params) -> tuple[Row, float]:
    """The braking row; near rest inside the margin (no authority) the exact HOCBF row."""
    a_f, A = model.position_accel(x)
    row = braking_row(bv, model.position_velocity(x), a_f, A, params)
    return row if row is not None else hocbf_row(model, x, bv, params, exact=True)


def _terms_of(name: str, row: RowFn) -> TermsFn:
    """The terms of a form whose row needs only h_s at the robot."""
    def terms(model: RelativeDegree2, x: np.ndarray, barrier: Barrier, bv: BarrierValue,
              params: Params) -> SafetyTerms:
        r, psi1 = row(model, x, bv, params)
        return SafetyTerms(r, psi1, bv, name, math.nan, 0)
    return terms


def backup_terms(model: RelativeDegree2, x: np.ndarray,  # x [n]
                 barrier: Barrier, bv: BarrierValue, params: Params) -> SafetyTerms:
    """"backup": the backup row while h_s >= h_margin, else the exact HOCBF (recovery: with
    alpha_s linear on negative values it asks for an outward acceleration that grows with the
    depth, so the robot leaves the margin; docs/design/maths.md)."""
    terms = backup_row(model, x, barrier, bv, params)
    if terms.f_star > 0.0:
        return terms
    if bv.h >= params.h_margin + BACKUP_SKIP and float(bv.grad @ model.position_velocity(x)) >= 0.0:
        # least at the robot, far from the margin and not approaching: the row (J = 0) is met by any u;
        # the HOCBF there only asked for the impossible (far-field curvature at speed) and braked
        return terms
    # h is least at the robot itself (at rest, or moving away / along): d/dt h_bk = n^T v
    # does not depend on u there, so the exact HOCBF on h_s carries the row; inside the
    # margin its linear alpha on negative values pushes the robot out (recovery)
    row, psi1 = hocbf_row(model, x, bv, params, exact=True)
    mode = "recovery" if bv.h < params.h_margin else "hocbf"
    return SafetyTerms(row, psi1, bv, mode, terms.h_bk, terms.n_samples, 0.0, terms.extra, terms.h_cert)


SAFETY_FORM_TABLE: dict[str, SafetyForm] = {f.name: f for f in (
    SafetyForm("backup", _hocbf, backup_terms, loose_at_robot=True),
    SafetyForm("hocbf", _hocbf, _terms_of("hocbf", _hocbf)),
    SafetyForm("hocbf_printed", _hocbf_printed, _terms_of("hocbf_printed", _hocbf_printed)),
    SafetyForm("braking", _braking, _terms_of("braking", _braking)),
)}
# shared.params sits below shared.safety and cannot import this table: it lists the names, and
# the two must agree (a form in one and not the other fails here, at import)
if tuple(SAFETY_FORM_TABLE) != SAFETY_FORMS:
    raise ImportError(f"shared.safety.cbf: the safety forms {list(SAFETY_FORM_TABLE)} differ from "
                      f"shared.params.SAFETY_FORMS {list(SAFETY_FORMS)}")


def safety_form(name: str) -> SafetyForm:
    try:
        return SAFETY_FORM_TABLE[name]
    except KeyError:
        raise ValueError(f"safety_form: expected one of {list(SAFETY_FORM_TABLE)}, got {name!r}") from None


def robot_value(model: RobotModel, x: np.ndarray, barrier: Barrier, params: Params) -> BarrierValue:  # x [n]
    """h_s at the robot, to the tolerance its safety row needs: a relative-degree-2 model under a form with
    loose_at_robot (the default "backup") at the samples' tolerance (SAMPLE_TOL max(|h|, SAMPLE_FLOOR): 1e-5 m
    near a surface, where its certificate asks for BACKUP_TOL = 2 mm; h - error_bound <= h_s <= h) on the
    barrier's robot warm start (SafetyBarrier.robot_evaluate); every other row, or a barrier without loose
    samples, evaluate's own (1e-9). At indoor_500k's states near surfaces the loose value sums 292 splats
    at the median where evaluate sums 1,446 (issue 31)."""
    p = model.position(x)
    if model.position_relative_degree != 2 or not safety_form(params.safety_form).loose_at_robot:
        return barrier.evaluate(p)
    val, err = sample_value(barrier, p, at_robot=True)
    if err <= val.error_bound:  # evaluate's (a barrier without loose samples: err 0)
        return val
    # the samples' err (padded for the kernel's rounding) as its error bound: the one the certificate takes
    return BarrierValue(val.h, val.grad, val.hess, val.rho_min, val.n_evaluated, err, val.grad_error_bound,
                        val.hess_error_bound, val.n_derivs)


def safety_terms(model: RobotModel, x: np.ndarray,  # x [n]
                 barrier: Barrier, params: Params, bv: BarrierValue | None = None) -> SafetyTerms:
    """The hard safety row for any model and form: what the filter and the safety service use
    (relative degree 1: the first-order row; 2: params.safety_form's terms, SAFETY_FORM_TABLE);
    bv: h_s at the robot (default robot_value's: the tolerance the form's row needs)."""
    if bv is None:
        bv = robot_value(model, x, barrier, params)
    if model.position_relative_degree == 1:
        row, psi1 = first_order_row(cast(RelativeDegree1, model), x, bv, params)
        return SafetyTerms(row, psi1, bv, "first_order", math.nan, 0)
    return safety_form(params.safety_form).terms(cast(RelativeDegree2, model), x, barrier, bv, params)


def sampled_data_margin(dt: float, u_max: float, a_max: float, m: int = 3) -> float:
    """Margin [m] that keeps the braking barrier's sampled-data drift on the safe side.

    Held over one period dt, the input moves |v|^2/(2 a) by up to dt^2 |u|^2/(2 a) more
    than the continuous-time row accounts for (|u|^2 <= m u_max^2 in the box); on h_b < 0
    the row restores at NEG_SLOPE, so the drift settles within that error / (dt NEG_SLOPE).
    """
    return dt * m * u_max ** 2 / (2.0 * a_max * NEG_SLOPE)


def backup_margin(dt: float, u_max: float, a_max: float, lip: float, m: int = 3) -> float:
    """Margin [m] the backup rows need between ticks: h_s >= h_margin - backup_margin while the
    sampled h_bk >= 0 at the ticks (docs/design/maths.md, "The margin").

    The certificate loses at most BACKUP_TOL (at h_bk = 0). Within a tick, with u held, the robot
    is p(t) = p + v t + u t^2/2, within (a + |u|) t^2/2 of the point |v| t along its stopping
    segment (or of its end, when |v| t passes it), so by the Lipschitz bound L of h_s,
    h_s(p(t)) >= min over the segment - L (a + |u|) dt^2 / 2, |u| <= sqrt(m) u_max, with
    L = lip a bound on |grad h_s| where h_s >= the floor h_margin - backup_margin
    (shared.safety.lipschitz.gradient_bound(barrier, floor); `backup_floor` finds it).
    """
    a = min(a_max, u_max)
    return BACKUP_TOL + lip * (a + math.sqrt(m) * u_max) * dt * dt / 2.0


def backup_floor(barrier: Barrier, dt: float, params: Params, m: int = 3) -> tuple[float, float]:
    """(floor, L): the documented floor h_margin - backup_margin(dt, ..., L) of h_s between ticks
    (while the certified h_bk >= 0 at the ticks), with L = G(floor) the map's gradient bound at
    that level (the highest level, 1 cm apart from h_margin down, that the floor clears; -inf if none)."""
    lip = lipschitz_of(barrier)
    level = params.h_margin
    for _ in range(100):  # levels 1 cm apart downwards: the first whose bound keeps the floor above it
        g = lip(level)
        if not math.isfinite(g):
            break
        floor = params.h_margin - backup_margin(dt, params.u_max_accel, params.a_max, g, m)
        if floor >= level:
            return floor, g
        level -= 0.01
    return -math.inf, math.inf
