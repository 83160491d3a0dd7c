"""Where h_s is least on the stopping segment, with a certificate between the samples.

The backup row (shared.safety.cbf.backup_row) needs the minima of h(f) = h_s(p + f d vhat),
f in [0, 1], d the braking distance. A fixed number of samples misses a thin dip at speed
(issue 29: a point splat between two samples 14 cm apart read +2 mm where the dense value was
-1.23 cm). Here the spacing is tied to the map's own gradient bound: `lip(level)` bounds
|grad h_s| wherever h_s >= level (shared.safety.lipschitz: from the splats' covariances, per
map), and on an interval [f_i, f_i+1] of length w = (f_i+1 - f_i) d,

    lb_i = (h_i + h_i+1 - G w) / 2 >= T   with G = lip(T)   proves   h >= T on it

(if h fell below T inside, h >= T between each end and its crossing, so h_i + h_i+1 - 2T <= G w).
G is the smaller of the map-wide bound and the barrier's bound on this very segment
(`segment_lipschitz`: the splats near it; the map-wide one is set by its worst splat anywhere).
Every interval whose lb_i is below the target  T = min(min_j h_j - tol, h_margin + skip)  is split
(into as many pieces as that bound asks for, at most SPLIT_MAX per round) until none is. Then
min_f h(f) >= T: the sampled minima carry the rows, and the true minimum is within tol of them (or
far from the margin). If the sample budget runs out first, the result says so and carries a
certified lower bound (`_fallback_bound`), which the row uses (never fail open).

The samples' tolerance (issue 31 item 3). A sample is h_E = -(1/beta) log S_E over the splats the
kernel evaluated (SafetyBarrier.sample_h_many), to tol max(|h_E|, floor) with tol = SAMPLE_TOL,
floor = SAMPLE_FLOOR, not to the barrier's 1e-9 max(|h|, 1 mm) (~1e-12 m near a surface, where the
certificate asks for BACKUP_TOL = 2 mm). The truncation only leaves positive terms out: the full sum
is S_E + R with 0 <= R <= T (T the tail's bound, shared.safety.barrier), and the kernel stops once
T / (beta S_E) <= tol max(|h_E|, floor). So

    0 <= h_E - h_s = (1/beta) log(1 + R / S_E) <= R / (beta S_E) <= err = tol max(|h_E|, floor),

i.e. h_E - err <= h_s <= h_E (err is taken with tol (1 + SAMPLE_ERR_PAD), above the rounding of the
stop). Everything certified uses the lower values lows = hs - err: the intervals' bounds
lb_i = (low_i + low_i+1 - G w) / 2, the split's min(low_i, low_i+1) - T, `lower_bound` and the fallback
bound. The target keeps the computed values (h_min = min hs), so the certificate says what it said
(min h >= T = min hs - tol - ...). The returned hs stay the computed values: they place the minima (the
rows take `sample_value` at the vertices, the same tolerance with a gradient, and keep a vertex unless it
reads above hs[i]: hs[i] is an upper value, so a vertex may be kept where h_s(f_i) is up to err lower, inside
BACKUP_TOL, while h_cert comes from the lower values) and, as an upper bound of h_s at a point of the
segment, min hs is still >= the true minimum. The ends get the same err: h0 (evaluate's, an over-estimate)
and h1 (the row's sample_value: SafetyBarrier.sample_evaluate at the samples' tolerance).
The price: err <= 1e-5 m where |h| <= 0.1 m (0.5% of BACKUP_TOL, a
few more splits); the gain: the cut falls by ln(tol floor / (1e-9 max(|h|, 1 mm))) / beta, ~0.24 m at
beta 50, h = 5 cm, and with it the splats a sample sums. A barrier without sample_h_many gives its
h_many, taken as exact (err = 0, as before).

The curvature bound (issue 31 item 3; shared.safety.curvature_kernels). At the first round that would
split, the barrier's `segment_curvature` gives (M, log_far, T) for a capsule around the segment, and an
interval is then also certified by min(low_i, low_i+1) - M_w w^2 / 8 - eps (M_w <= M the soft-min's
weighted curvature bound from T and the interval's upper values, eps from log_far and the
segment's gradient bound at every level), wherever the gradient bound's lb_i falls short of the target;
the split takes the fewer pieces the two ask for. Both bounds are certified, so their maximum is.

The local minima of the samples within `band` of the lowest (and f = 1 always) are refined by
a parabola through the three samples around each and returned lowest first.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from shared.safety.barrier import BarrierValue
from shared.safety.curvature_kernels import curvature_lower, curvature_pieces
from shared.safety.interfaces import Barrier
from shared.safety.level_table import LEVEL_GRID, keep_level_table, level_table
from shared.safety.segment_kernels import _lower_values, _minima

SPLIT_MAX = 16  # pieces an interval is split into per round
MAX_ROUNDS = 12
UNCERTIFIED_DEPTH = 1.0  # [m] below the lowest sample: the bound when none can be certified (the row brakes)
FALLBACK_LEVELS = 40  # levels tried (LEVEL_STEP apart, downwards) for the bound when the budget ran out
SAMPLE_TOL = 1e-4  # the samples' tolerance, relative to max(|h|, SAMPLE_FLOOR) (the barrier's own: 1e-9)
SAMPLE_FLOOR = 0.1  # [m]: a sample's error is at most 1e-5 m where |h| <= 0.1 m (BACKUP_TOL: 2 mm)
# (filter step p99 on indoor_500k's legs, under load: 1e-9 / 1 mm 1.85-2.0 ms, 1e-6 / 1 mm 1.50,
# 1e-4 / 0.1 m 1.24-1.37, 1e-4 / 1 m and 3e-4 / 1 m 1.14-1.38: no faster beyond the noise)

Lipschitz = Callable[[float], float]
"""level [m] -> a bound on |grad h_s| wherever h_s >= level (inf: none)."""


@dataclass(frozen=True)
class SegmentSamples:
    fs: np.ndarray  # [K] sample positions on the segment, sorted, fs[0] = 0, fs[-1] = 1
    hs: np.ndarray  # [K] the computed h_E at them (>= h_s there; they place the minima and the target)
    n_eval: int  # barrier evaluations made here (h only)
    certified: bool  # every interval's lower bound reached the target
    lower_bound: float  # certified lower bound of min_f h(f) [m]: min_i lb_i (>= the target) when certified
    lip: float = math.nan  # the gradient bound the target's level used
    lows: np.ndarray | None = None  # [K] certified lower values hs - err (<= h_s there): the bounds use them


def lower_bounds(fs: np.ndarray, hs: np.ndarray, d: float, lip: float) -> np.ndarray:  # -> [K-1]
    """The Lipschitz lower bound of h on each interval between two samples."""
    out: np.ndarray = 0.5 * (hs[:-1] + hs[1:] - lip * np.diff(fs) * d)
    return out


def certified_samples(barrier: Barrier, p: np.ndarray, vhat: np.ndarray, d: float,  # p, vhat [3]
                      h0: float, h1: float, margin: float, lip: Lipschitz, tol: float, skip: float,
                      ds: float, max_samples: int, slack: float = 0.0, grid: bool = False) -> SegmentSamples:
    """Samples of h on q(f) = p + f d vhat, spaced so that no dip deeper than
    tol + slack (h_min - margin)^+ below the sampled minimum h_min (nor below margin + skip) lies
    between two of them (module docstring). h0 = h(q(0)), h1 = h(q(1)) are known; ds is the first
    spacing (the gradient bound certifies far from surfaces with few samples: refined where needed).
    The samples are to SAMPLE_TOL where the barrier has sample_h_many, their lower values in every
    bound (`lows`; module docstring).

    grid=True says that lip is shared.safety.lipschitz.lipschitz_of(barrier)'s (constant between
    LEVEL_STEP levels, capped at LEVEL_TOP): on a barrier with `segment_rounds` (SafetyBarrier) the
    whole loop then runs in one numba call (shared.safety.segment_kernels), the same samples and
    the same result as the loop below (tests/safety/test_backup_segment_rounds.py)."""
    sample = sampler_of(barrier)
    rounds = getattr(barrier, "segment_rounds", None) if grid else None
    if rounds is not None and sample is not None and finite_segment(p, vhat, d):
        return _numba_rounds(barrier, rounds, p, vhat, d, h0, h1, margin, lip, tol, skip, ds, max_samples, slack)
    local = getattr(barrier, "segment_gradient_bound", None)
    g_all = math.inf if local is None else float(local(p, p + d * vhat))  # at every level (the curvature's h_up)
    lip = tightened_by(lip, g_all)
    curvature = getattr(barrier, "segment_curvature", None)
    big_m = log_far = math.nan  # the curvature bound: asked for at the first round that would split
    t_sums = np.zeros(0)  # and its weighted sums T_k
    if sample is None:  # a barrier without loose samples: its h_many, taken as exact (as before)
        h_of, scale, floor = barrier.h_many, 0.0, 0.0
    else:
        s_tol, floor, scale = sample(SAMPLE_TOL, SAMPLE_FLOOR)
        h_of = functools.partial(barrier.sample_h_many, tol=s_tol, h_floor=floor)  # type: ignore[attr-defined]
    k = max(int(math.ceil(d / ds)), 2)
    fs = np.linspace(0.0, 1.0, k + 1)
    hs = np.empty(k + 1)
    hs[0], hs[-1] = h0, h1
    hs[1:k] = h_of(p + np.outer(fs[1:k] * d, vhat))
    n_eval = k - 1
    g = math.nan
    for _ in range(MAX_ROUNDS):
        lows = hs - sample_errors(hs, scale, floor)
        target = min(target_of(float(hs.min()), margin, tol, slack), margin + skip)
        g = lip(target)
        if not math.isfinite(g):
            break
        lb = lower_bounds(fs, lows, d, g)
        bad = np.flatnonzero(lb < target)
        if bad.size > 0 and math.isnan(big_m) and curvature is not None:
            big_m, log_far, t_sums = curvature(p, p + d * vhat, max(h0, h1))
        if not math.isnan(big_m):  # the curvature bound where the gradient's falls short (segment_kernels)
            for i in bad.tolist():
                lb[i] = max(lb[i], curvature_lower(lows[i], lows[i + 1], hs[i], hs[i + 1], (fs[i + 1] - fs[i]) * d,
                                                   big_m, log_far, g_all, barrier.beta, t_sums))  # type: ignore[attr-defined]
            bad = np.flatnonzero(lb < target)
        if bad.size == 0:  # >= target; a bound (docstring)
            return SegmentSamples(fs, hs, n_eval, True, float(lb.min()), g, lows)
        lo = np.minimum(lows[bad], lows[bad + 1])
        width = np.diff(fs)[bad] * d
        n_lip = np.ceil(g * width / (2.0 * np.maximum(lo - target, tol)))
        if not math.isnan(big_m):
            n_lip = np.array([min(n, curvature_pieces(lows[i], lows[i + 1], hs[i], hs[i + 1], w, big_m, log_far,
                                                      g_all, barrier.beta, target, t_sums))  # type: ignore[attr-defined]
                              for n, i, w in zip(n_lip.tolist(), bad.tolist(), width.tolist(), strict=True)])
        pieces = np.clip(n_lip, 2, SPLIT_MAX).astype(int)
        if n_eval + int((pieces - 1).sum()) > max_samples:
            break
        new_f = np.concatenate([fs[i] + (fs[i + 1] - fs[i]) * np.arange(1, n) / n for i, n in zip(bad, pieces)])
        new_h = h_of(p + np.outer(new_f * d, vhat))
        n_eval += len(new_f)
        fs = np.concatenate([fs, new_f])
        hs = np.concatenate([hs, new_h])
        order = np.argsort(fs, kind="stable")
        fs, hs = fs[order], hs[order]
    lows = hs - sample_errors(hs, scale, floor)
    return SegmentSamples(fs, hs, n_eval, False, _fallback_bound(fs, lows, d, lip), g, lows)


def sampler_of(barrier: Barrier) -> Callable[[float, float], tuple[float, float, float]] | None:
    """The barrier's loose samples (SafetyBarrier.sample_tolerance, .sample_h_many), or None."""
    tolerance = getattr(barrier, "sample_tolerance", None)
    return tolerance if tolerance is not None and hasattr(barrier, "sample_h_many") else None


def sample_value(barrier: Barrier, q: np.ndarray, at_robot: bool = False) -> tuple[BarrierValue, float]:  # q [3]
    """(h_s with its derivatives at q, err): the barrier's sample_evaluate at the samples' tolerance where it
    has one (h - err <= h_s <= h, err = sample_errors'; a gradient for a row, not evaluate's 1e-9), else
    evaluate (err 0, taken as exact as everywhere else). at_robot: on the robot's own warm start
    (robot_evaluate: the robot's track, not the samples'; shared.safety.cbf.robot_value)."""
    sample = sampler_of(barrier)
    evaluate = getattr(barrier, "robot_evaluate" if at_robot else "sample_evaluate", None)
    if sample is None or evaluate is None:
        return barrier.evaluate(q), 0.0
    s_tol, floor, scale = sample(SAMPLE_TOL, SAMPLE_FLOOR)
    val: BarrierValue = evaluate(q, tol=s_tol, h_floor=floor)
    return val, scale * max(abs(val.h), floor)


def sample_errors(hs: np.ndarray, scale: float, floor: float) -> np.ndarray:  # [K] -> [K]
    """err = scale max(|h_E|, floor): h_E - err <= h_s <= h_E at a sample (module docstring);
    the same float operations as segment_kernels._lower."""
    out: np.ndarray = scale * np.maximum(np.abs(hs), floor)
    return out


def finite_segment(p: np.ndarray, vhat: np.ndarray, d: float) -> bool:  # p, vhat [3]
    """Every coordinate of the segment finite (a sum is finite only where every term is: inf and NaN
    propagate; an overflow counts as not finite, and takes the Python loop: the same result)."""
    return math.isfinite(sum(p.tolist()) + sum(vhat.tolist()) + d)


def _numba_rounds(barrier: Barrier, rounds: Callable[..., Any], p: np.ndarray, vhat: np.ndarray, d: float,
                  h0: float, h1: float, margin: float, lip: Lipschitz, tol: float, skip: float, ds: float,
                  max_samples: int, slack: float) -> SegmentSamples:
    """certified_samples on SafetyBarrier.segment_rounds: the level table of lip (per barrier, filled
    as levels are met); the segment's own bound is taken there (the same as segment_lipschitz's); the
    fallback bound in Python when not certified."""
    sample = barrier.sample_tolerance(SAMPLE_TOL, SAMPLE_FLOOR)  # type: ignore[attr-defined]
    fs, hs, n_eval, certified, lb, g, g_seg, tab = rounds(
        p, vhat, d, h0, h1, (margin, tol, skip, slack, ds), (max_samples, MAX_ROUNDS, SPLIT_MAX),
        LEVEL_GRID, lip, level_table(barrier), sample)
    keep_level_table(barrier, tab)
    lows = _lower_values(hs, sample[2], sample[1])
    if certified:
        return SegmentSamples(fs, hs, n_eval, True, lb, g, lows)
    return SegmentSamples(fs, hs, n_eval, False, _fallback_bound(fs, lows, d, tightened_by(lip, g_seg)), g, lows)


def segment_lipschitz(barrier: Barrier, a: np.ndarray, b: np.ndarray, lip: Lipschitz) -> Lipschitz:
    """lip tightened on the segment [a, b] by the barrier's own bound there, when it has one
    (SafetyBarrier.segment_gradient_bound: from the splats near the segment, at every level): both
    bound |grad h_s| on the segment where h_s >= level, so their minimum does. The map-wide bound
    is set by its worst splat anywhere (near surfaces at negative levels, 6-12 on indoor_500k, where
    the local one is ~1.2-2): the samples' spacing grows by that factor."""
    local = getattr(barrier, "segment_gradient_bound", None)
    return lip if local is None else tightened_by(lip, float(local(a, b)))


def tightened_by(lip: Lipschitz, g_seg: float) -> Lipschitz:
    """min(lip(level), g_seg): lip where g_seg is no bound (inf, NaN: a centre on the segment)."""
    if not g_seg < math.inf:
        return lip

    def tightened(level: float) -> float:
        return min(lip(level), g_seg)
    return tightened


def _fallback_bound(fs: np.ndarray, hs: np.ndarray, d: float, lip: Lipschitz, step: float = 0.01) -> float:
    """A certified lower bound of min h when the target was not reached: the highest level lam
    (from the lowest sample down, `step` apart) whose bound G = lip(lam) gives min_i lb_i >= lam;
    then h >= min_i lb_i >= lam (lb_i >= lam proves h >= lb_i on interval i, since G is a bound
    on {h >= lb_i} too). None found: UNCERTIFIED_DEPTH below the lowest sample (the row brakes)."""
    lam = math.floor(float(hs.min()) / step) * step
    for _ in range(FALLBACK_LEVELS):
        g = lip(lam)
        if not math.isfinite(g):
            break
        lb = float(lower_bounds(fs, hs, d, g).min())
        if lb >= lam:
            return lb
        lam -= step
    return float(hs.min()) - UNCERTIFIED_DEPTH


def target_of(h_min: float, margin: float, tol: float, slack: float) -> float:
    """The level every interval's lower bound must reach: h_min - tol - slack (h_min - margin)^+."""
    return h_min - tol - slack * max(h_min - margin, 0.0)


def local_minima(hs: np.ndarray, band: float, max_rows: int) -> list[int]:
    """Indices of the local minima of the samples within `band` of the lowest, lowest first,
    at most max_rows of them; the last sample (f = 1, the stopping point) always included.
    (One numba call, `_minima`: the numpy form, `local_minima_numpy`, cost ~14 us a call in array
    set-up on the 10-100 samples of a segment; the same indices, ties in the same order.)"""
    out: list[int] = _minima(np.ascontiguousarray(hs, dtype=np.float64), float(band), int(max_rows)).tolist()
    if len(hs) - 1 not in out:
        out.append(len(hs) - 1)
    return out


def local_minima_numpy(hs: np.ndarray, band: float, max_rows: int) -> list[int]:
    """local_minima in numpy (the reference of tests/safety/test_backup_segment_minima.py)."""
    k = len(hs)
    left = np.empty(k, dtype=bool)
    right = np.empty(k, dtype=bool)
    left[0], right[-1] = True, True
    left[1:] = hs[1:] <= hs[:-1]
    right[:-1] = hs[:-1] < hs[1:]  # a plateau counts once, at its last sample
    right[-1] = True
    idx = np.flatnonzero(left & right & (hs <= float(hs.min()) + band))
    idx = idx[np.argsort(hs[idx], kind="stable")][:max_rows]
    out = [int(i) for i in idx]
    if k - 1 not in out:
        out.append(k - 1)
    return out


def vertex(fs: np.ndarray, hs: np.ndarray, i: int) -> float:
    """The vertex of the parabola through samples i-1, i, i+1 (0 < i < K-1), kept within
    [f_i-1, f_i+1]; f_i when the three are not convex."""
    fa, fb, fc = fs[i - 1], fs[i], fs[i + 1]
    ha, hb, hc = hs[i - 1], hs[i], hs[i + 1]
    num = (fb - fa) ** 2 * (hb - hc) - (fb - fc) ** 2 * (hb - ha)
    den = (fb - fa) * (hb - hc) - (fb - fc) * (hb - ha)
    if not den < -1e-300:  # convex: den < 0 for this sign convention
        return float(fb)
    return float(min(max(fb - 0.5 * num / den, fa), fc))
