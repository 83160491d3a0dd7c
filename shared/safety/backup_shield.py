"""The backup value from tick to tick: the held input may not lower h_bk below min(h_bk, 0).

The backup rows (shared.safety.cbf.backup_row) hold in continuous time; with the input held over
a tick, h_bk at the next tick can end up lower than the rows allow (issue 29: the sampled h_bk
reached -1.7 cm at the ticks of the adversarial loops), and the margin formula
(`backup_margin`) assumes h_bk >= 0 at the ticks. So the filter checks the tick it is about to
command: with u held for dt the state becomes x+ (exact zero-order hold), and unless

    h_bk(x+) >= min(h_bk(x), 0)          (h_bk(x+) certified the same way as h_bk(x))

the robot brakes along its stopping segment instead. Braking is the backup policy: with
u = -a vhat held, p moves along the current segment and its end does not move, so the new segment
is a suffix of the old one and the true min over it cannot fall; a robot that would stop within
the tick gets u = -v/dt (it stops at p + v dt/2, at most a dt^2/8 past the segment's end: 0.1 mm at
50 Hz, 0.3 mm at 20 Hz). Hence, from a start with h_bk >= 0, the true value at every tick is
>= -BACKUP_TOL - G a dt^2/8, and the margin formula's premise holds.

The check is skipped when it cannot fail: every point of the new segment is within
D = max(dist(p+, S), dist(e+, S)) of the old segment S (e the stopping point; the distance to a
convex set is convex along a line, so its maximum on the new segment is at an end), so
min h_s over it >= min over the old one - G D (G the map's gradient bound at the margin,
shared.safety.lipschitz), and h_cert - G D >= 0 proves it (h_cert: the certified lower bound of
the true h_bk that backup_row found, SafetyTerms.h_cert).

The samples at x+ (issue 31). `backup_value` takes every value of h_s, the segment's two ends
included, from the barrier's loose samples (shared.safety.backup_segment.sampler_of: h_E =
sample_h_many, to SAMPLE_TOL max(|h_E|, SAMPLE_FLOOR) instead of the barrier's 1e-9 max(|h|, 1 mm)).
The truncation only leaves positive terms of the soft-min's sum out, so (backup_segment's docstring)

    h_E - err <= h_s <= h_E,   err = sample_errors(h_E) <= 1e-5 m where |h| <= 0.1 m.

Every value that certifies something is the lower one, h_E - err: the early test
(l0 + l1 - G d) / 2 >= h_margin + skip on the ends, certified_samples' interval bounds, and the
value returned (min over the samples of h_E - err, or the certified bound below it), which the
shield compares with min(h_bk, 0): with the old exact ends it returned min(h0, ..., h1); each lower
value is <= the exact one, so it can only be lower by err (brake where the old one did not, never
the other way) except where the samples themselves move. A barrier without sample_h_many keeps
h_many (err = 0: the old values).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import Any

import numpy as np

from shared.params import Params
from shared.safety.backup_segment import (
    MAX_ROUNDS,
    SAMPLE_FLOOR,
    SAMPLE_TOL,
    SPLIT_MAX,
    _fallback_bound,
    certified_samples,
    finite_segment,
    sample_errors,
    sampler_of,
    tightened_by,
)
from shared.safety.cbf import (
    BACKUP_DS,
    BACKUP_MAX_SAMPLES,
    BACKUP_SKIP,
    BACKUP_SLACK,
    BACKUP_TOL,
    short_dot,
    stopping_distance,
)
from shared.safety.interfaces import Barrier, RelativeDegree2
from shared.safety.level_table import LEVEL_GRID, keep_level_table, level_table
from shared.safety.lipschitz import lipschitz_of
from shared.safety.segment_kernels import _lower_values


def backup_value(model: RelativeDegree2, x: np.ndarray, barrier: Barrier, params: Params) -> float:  # x [n]
    """A certified-sampled h_bk of state x (as backup_row's, without the rows): the least LOWER value
    h_E - err of the loose samples of h_s on the stopping segment - h_margin, or the certified bound
    where the budget ran out (module docstring: h_E - err <= h_s <= h_E)."""
    a = min(params.a_max, params.u_max_accel)
    m = params.h_margin
    p = model.position(x)
    v = model.position_velocity(x)
    speed = math.sqrt(float(v.dot(v)))  # = np.linalg.norm(v), bitwise
    d = stopping_distance(speed, a)
    if speed < 1e-9 or d < 1e-6:
        return barrier.h(p) - m
    vhat = v / speed
    sample = sampler_of(barrier)
    fused = getattr(barrier, "segment_low", None)
    if fused is not None and sample is not None and finite_segment(p, vhat, d):
        return _fused_value(barrier, fused, p, vhat, d, m, sample(SAMPLE_TOL, SAMPLE_FLOOR))
    ends = np.empty((2, 3))
    ends[0], ends[1] = p, p + vhat * d
    if sample is None:  # no loose samples: h_many, exact (err = 0)
        hs_end = np.asarray(barrier.h_many(ends), dtype=np.float64)
        lows_end = hs_end
    else:
        s_tol, floor, scale = sample(SAMPLE_TOL, SAMPLE_FLOOR)
        hs_end = np.asarray(barrier.sample_h_many(ends, tol=s_tol, h_floor=floor),  # type: ignore[attr-defined]
                            dtype=np.float64)
        lows_end = hs_end - sample_errors(hs_end, scale, floor)
    h0, h1 = (float(h) for h in hs_end.tolist())
    l0, l1 = (float(h) for h in lows_end.tolist())
    lip = lipschitz_of(barrier)
    if (l0 + l1 - lip(m + BACKUP_SKIP) * d) / 2.0 >= m + BACKUP_SKIP:
        return min(l0, l1) - m  # certified h_s >= margin + skip everywhere on it (so > 0 >= min(h_bk, 0))
    # h0, h1: the computed values (certified_samples takes their err itself, like its own samples')
    seg = certified_samples(barrier, p, vhat, d, h0, h1, m, lip, BACKUP_TOL, BACKUP_SKIP, BACKUP_DS,
                            BACKUP_MAX_SAMPLES, BACKUP_SLACK, grid=True)
    low = float((seg.hs if seg.lows is None else seg.lows).min())
    return (low if seg.certified else min(low, seg.lower_bound)) - m


def _fused_value(barrier: Barrier, fused: Callable[..., Any], p: np.ndarray, vhat: np.ndarray, d: float, m: float,
                 sample: tuple[float, float, float]) -> float:
    """backup_value's ends, early test and certified samples in one numba call (SafetyBarrier.segment_low):
    the same values, bitwise, as the calls below it in backup_value (tests/safety/test_backup_value_fused.py)."""
    lip = lipschitz_of(barrier)
    certified, low, fs, hs, g_seg, tab = fused(p, vhat, d, lip(m + BACKUP_SKIP), (m, BACKUP_TOL, BACKUP_SKIP,
                                               BACKUP_SLACK, BACKUP_DS), (BACKUP_MAX_SAMPLES, MAX_ROUNDS, SPLIT_MAX),
                                               LEVEL_GRID, lip, level_table(barrier), sample)
    keep_level_table(barrier, tab)
    if certified:
        return float(low) - m
    lows = _lower_values(hs, sample[2], sample[1])
    return min(float(low), _fallback_bound(fs, lows, d, tightened_by(lip, g_seg))) - m


def _to_segment(q: tuple[float, ...], a: tuple[float, ...], b: tuple[float, ...]) -> float:  # q, a, b: 3 floats
    """The distance from q to the segment [a, b] (plain floats: this runs every tick, on 3-vectors)."""
    abx, aby, abz = b[0] - a[0], b[1] - a[1], b[2] - a[2]
    qx, qy, qz = q[0] - a[0], q[1] - a[1], q[2] - a[2]
    den = abx * abx + aby * aby + abz * abz
    t = 0.0 if den <= 0.0 else min(max((qx * abx + qy * aby + qz * abz) / den, 0.0), 1.0)
    return math.sqrt((qx - t * abx) ** 2 + (qy - t * aby) ** 2 + (qz - t * abz) ** 2)


def _stop_point(p: list[float], v: list[float], a: float) -> tuple[float, ...]:  # p, v: 3 floats
    """p + v |v| / (2 a): the end of the stopping segment."""
    k = math.sqrt(v[0] ** 2 + v[1] ** 2 + v[2] ** 2) / (2.0 * a)
    return (p[0] + k * v[0], p[1] + k * v[1], p[2] + k * v[2])


def segment_shift(model: RelativeDegree2, x: np.ndarray, x_next: np.ndarray, a: float) -> float:
    """D: the farthest any point of x_next's stopping segment is from x's (as sets). The distance
    to a convex set is convex along a line, so the farthest is at one of the new segment's ends."""
    p, v = model.position(x).tolist(), model.position_velocity(x).tolist()
    p1, v1 = model.position(x_next).tolist(), model.position_velocity(x_next).tolist()
    e, e1 = _stop_point(p, v, a), _stop_point(p1, v1, a)
    return max(_to_segment(tuple(p1), tuple(p), e), _to_segment(e1, tuple(p), e))


def braking_input(model: RelativeDegree2, x: np.ndarray, params: Params, dt: float) -> np.ndarray | None:
    """The input that brakes along the stopping segment for one tick: p'' = -a vhat, or -v/dt
    when the robot would stop within the tick; None when the model cannot give it exactly."""
    a = min(params.a_max, params.u_max_accel)
    v = model.position_velocity(x)
    speed = float(np.linalg.norm(v))
    want = -a * v / speed if speed >= a * dt else -v / dt
    a_f, A = model.position_accel(x)
    if speed == 0.0:
        u = np.zeros(model.m)
    elif model.accel_rows_orthonormal:  # A A^T = I: A^T b meets A u = b (lstsq and allclose cost ~0.3 ms a brake)
        u = A.T @ (want - a_f)
    else:
        u = np.linalg.lstsq(A, want - a_f, rcond=None)[0]
    lo, hi = model.u_bounds(params)
    if bool((u < lo - 1e-9).any() or (u > hi + 1e-9).any()):
        return None
    if not bool((np.abs(A @ u + a_f - want) <= 1e-9 + 1e-5 * np.abs(want)).all()):  # np.allclose's test, cheaper
        return None
    out: np.ndarray = np.clip(u, lo, hi)
    return out


def shield(model: RelativeDegree2, x: np.ndarray, u: np.ndarray, h_bk: float, h_cert: float, barrier: Barrier,
           params: Params, dt: float) -> tuple[np.ndarray, bool, int]:
    """(the input to command, whether it was replaced by braking, h_bk evaluations made: 0 or 1).
    h_bk: the sampled value at x; h_cert: the certified lower bound of the true one (SafetyTerms)."""
    if not math.isfinite(h_bk):
        return u, False, 0
    a = min(params.a_max, params.u_max_accel)
    x_next = model.step(x, u, dt)
    g = lipschitz_of(barrier)(params.h_margin)  # the new segment's h_s >= h_margin is what is proved
    if math.isfinite(h_cert) and h_cert - g * segment_shift(model, x, x_next, a) >= 0.0:
        return u, False, 0
    if backup_value(model, x_next, barrier, params) >= min(h_bk, 0.0):
        return u, False, 1
    u_b = braking_input(model, x, params, dt)
    if u_b is None:
        return u, False, 1
    return u_b, True, 1


# ---------------------------------------------------------------------------- the split loop's skip test

SHIELD_MODES = ("backup", "hocbf", "recovery")  # the backup form's modes: the ones the shield checks
W_REMAINDER = 1.5  # |w(v + dv) - w(v) - J_w dv| <= 1.5 |dv|^2 for w(v) = v |v| (|D^2 w[h, h]| <= 3 |h|^2)


@functools.lru_cache(maxsize=16)
def _box_vertices(lo: tuple[float, ...], hi: tuple[float, ...]) -> np.ndarray:  # -> [2^m, m]
    m = len(lo)
    bits = (np.arange(1 << m)[:, None] >> np.arange(m)[None, :]) & 1
    out: np.ndarray = np.where(bits == 1, np.asarray(hi)[None, :], np.asarray(lo)[None, :])
    out.setflags(write=False)
    return out


def _to_segment_many(Q: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:  # Q [K, 3] -> the largest distance
    ab = b - a
    den = float(ab @ ab)
    rel = Q - a
    if den > 0.0:
        rel = rel - np.clip(rel @ ab / den, 0.0, 1.0)[:, None] * ab
    return math.sqrt(float(np.einsum("ij,ij->i", rel, rel).max()))


def shift_bound(model: RelativeDegree2, x: np.ndarray, params: Params, dt: float) -> float:  # x [n]
    """D_box >= segment_shift(model, x, model.step(x, u, dt), a) for EVERY u in the input box.

    With u held the acceleration c = a_f + A u is constant over the tick (exact zero-order hold:
    p+ = p + v dt + c dt^2/2, v+ = v + c dt: both models of relative degree 2; checked against
    model.step at two corners, inf where it differs).
    dist(p+, S) is convex in u (p+ affine in u, S convex), so its maximum on the box is at a vertex.
    The new stopping point e+ = p+ + w(v+)/(2a), w(v) = v|v|, is not affine in u; its first-order
    part e_lin = p+ + (w(v) + J_w c dt)/(2a) (J_w = |v| I + v v^T/|v|) is, and |e+ - e_lin| <=
    W_REMAINDER (R dt)^2/(2a), R = max |c| over the box (a vertex: the norm is convex). So
    dist(e+, S) <= dist(e_lin, S) + that, and the first term's maximum is again at a vertex."""
    a = min(params.a_max, params.u_max_accel)
    p, v = model.position(x), model.position_velocity(x)
    s = float(np.linalg.norm(v))
    e = p + v * s / (2.0 * a)
    a_f, A = model.position_accel(x)
    lo, hi = model.u_bounds(params)
    U = _box_vertices(tuple(float(b) for b in lo), tuple(float(b) for b in hi))
    C = a_f[None, :] + U @ A.T  # [V, 3] the accelerations at the box's vertices
    J_w = s * np.eye(3) + (np.outer(v, v) / s if s > 0.0 else 0.0)
    P1 = p[None, :] + v[None, :] * dt + 0.5 * dt * dt * C
    V1 = v[None, :] + dt * C
    for k in (0, len(U) - 1):  # opposite corners (affine in u: a model that is not would show it there)
        x1 = model.step(x, U[k], dt)
        off_p = float(np.abs(model.position(x1) - P1[k]).max())
        if not max(off_p, float(np.abs(model.position_velocity(x1) - V1[k]).max())) <= 1e-9:
            return math.inf  # not a constant acceleration over the tick: no bound, always check
    E_lin = P1 + (v * s)[None, :] / (2.0 * a) + (dt / (2.0 * a)) * (C @ J_w.T)
    R = math.sqrt(float(np.einsum("ij,ij->i", C, C).max()))
    rem = W_REMAINDER * (R * dt) ** 2 / (2.0 * a)
    return max(_to_segment_many(P1, p, e), _to_segment_many(E_lin, p, e) + rem)


def quick_shift_bound(model: RelativeDegree2, x: np.ndarray, params: Params, dt: float) -> float:  # x [n]
    """A cheaper bound >= shift_bound, from norms only: |p+ - p| <= |v| dt + R dt^2/2 and
    |e_lin - e| <= |v| dt + R dt^2/2 + |J_w| R dt/(2a) (|J_w| = 2|v|), with R >= |a_f + A u| on the
    box from the columns' norms; it gives up the braking part's cancellation of v dt (the reason
    shift_bound is tight), so it decides only states far from the margin."""
    a = min(params.a_max, params.u_max_accel)
    v = model.position_velocity(x).tolist()
    s = math.sqrt(short_dot(v, v))
    a_f, A = model.position_accel(x)
    lo, hi = model.u_bounds(params)
    # on floats (the safety service runs this every tick): numpy's norms are sqrt(v.v) and norm(A, axis=0)
    # adds A's rows in turn, both short_dot's order, as is its `@`: R is numpy's, bitwise
    # (tests/safety/test_shield_box_bound.py)
    f = a_f.tolist()
    cols = [math.sqrt(short_dot(col, col)) for col in zip(*A.tolist(), strict=True)]
    reach = [max(abs(lo_i), abs(hi_i)) for lo_i, hi_i in zip(lo.tolist(), hi.tolist(), strict=True)]
    R = math.sqrt(short_dot(f, f)) + short_dot(cols, reach)
    return s * dt + 0.5 * R * dt * dt + s * R * dt / a + W_REMAINDER * (R * dt) ** 2 / (2.0 * a)


def shield_clear(model: RelativeDegree2, x: np.ndarray, mode: str, h_bk: float, h_cert: float, barrier: Barrier,
                 params: Params, dt: float) -> bool:
    """True when `shield` cannot replace ANY input of the box at x: the mode is not one it checks,
    h_bk is not finite (it passes every input then), or its skip test h_cert - G D >= 0 holds for
    D = shift_bound >= every input's D (or quick_shift_bound >= that). False: the QP's answer must go
    through `shield`."""
    if mode not in SHIELD_MODES or not math.isfinite(h_bk):
        return True
    if not math.isfinite(h_cert):
        return False
    if h_cert < 0.0:
        return False  # D >= 0: the skip test cannot pass for any input
    g = lipschitz_of(barrier)(params.h_margin)
    if h_cert - g * quick_shift_bound(model, x, params, dt) >= 0.0:
        return True
    return bool(h_cert - g * shift_bound(model, x, params, dt) >= 0.0)
