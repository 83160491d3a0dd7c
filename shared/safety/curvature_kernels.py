"""A certified curvature bound of h_s on a stopping segment: fewer samples where the backup row's
segment is held at the margin (issue 31 item 3; the derivation: docs/design/maths.md, "A curvature
certificate between two samples").

Split the soft-min's sum S = S_near + S_far: the near splats are those whose centre lies within
R_k = reach + c s_max,k + r_c of the capsule's axis [a, b] (class k), the far ones every other splat.
For every point q within r_c of the axis (so for every segment whose two ends are: the capsule is
convex), with h_near = -(1/beta) log S_near >= h_s:

    h_near'' >= -M along any line,   M = max_near (K_i + beta (1 + t_i^2)),
    K_i = c (lambda_max / (D^2 s_lb) + 3 sqrt(lambda_max) / D^2),   t_i = c sqrt(A_i) / D,

D = dist(mu_i, axis) - r_c <= |mu_i - q|, s_lb <= sqrt(u^T Sigma u + sigma^2) over the capsule (its
value at the axis' midpoint less the Lipschitz bound sqrt(lambda_max) / D of s over the distance, or
sqrt(lambda_min + sigma_i^2), lambda_min >= det / lambda_max^2, where that one is weak); and every far
splat has rho_i(q) >= reach - r_v, so S_far(q) <= N exp(-beta (reach - r_v)).

On an interval [q_a, q_b] of width w with certified lower values lo_a, lo_b of h_s and upper values
h_a, h_b (the samples: backup_segment), G_all a bound on |grad h_s| there at every level
(SafetyBarrier.segment_gradient_bound): h_s <= h_up = (h_a + h_b + G_all w) / 2 on it, so the far
weight W = S_far / S <= exp(log_far + beta h_up), and h_s = h_near - (1/beta) log(1 + S_far / S_near)
>= h_near - eps with eps = -log(1 - W) / beta; with h_near >= h_s at the ends and its curvature,

    h_s >= min(lo_a, lo_b) - M_w w^2 / 8 - eps   on the interval   (`curvature_lower`; M_w <= M below).

Next to the gradient bound's (lo_a + lo_b - G w) / 2 this certifies intervals ~4x longer near surfaces
(M ~ 90-240 1/m on indoor_500k and the donut: benchmarks.curvature_bound), so the rounds split less.

The weighted bound (stop 49). M is a maximum over every near splat, but h_near'' >= -sum_i w_i m_i with the
soft-min's weights w_i = exp(-beta (rho_i - h_near)), m_i = K_i + beta (1 + t_i^2): a thin splat near the
wall with a large m_i but a rho_i 5 cm above h weighs e^-2.5 of it. On the capsule rho_i >= rho_lb,i =
D_i - c s_ub,i - r_v (s_ub: s at the axis' midpoint plus sqrt(lambda_max) (L/2 + r_c) / D_i, or sqrt(A_i)),
and h_near <= h_up + eps on the interval, so w_i <= exp(-beta (rho_lb,i - h_up - eps)); with sum_i w_i = 1,
for any level m_k, sum_i w_i m_i <= m_k + sum_i w_i (m_i - m_k)^+, hence

    h_near'' >= -M_w,   M_w = min(M, min_k m_k + e^(beta (h_up + eps)) T_k),
    T_k = sum_near exp(-beta rho_lb,i) (m_i - m_k)^+,   m_k = beta 2^(k/4), k < N_THR,

the T_k summed by the same walk (kept in the capsule beside M: they do not depend on h). On the tail states
of indoor_500k M_w is ~4.5x below M (median 84 against 507 1/m), so the intervals certify ~2x longer.

One walk over the splats near a segment serves both bounds (`_segment_walk`): `_segment_curvature` (the
capsule's M, far weight and gradient bound) and `_segment_slope` (the gradient bound alone, on the segment
itself: SafetyBarrier.segment_gradient_bound and the rounds' start outside a capsule).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from shared.osutil import clear_stale_numba_cache
from shared.safety.barrier_kernels import _seg_dist2
from shared.safety.cell_kernels import _cell_box

# numba's cache does not see edits of the modules compiled in here
clear_stale_numba_cache(__file__, ("shared.safety.barrier_kernels", "shared.safety.cell_kernels"))

W_MAX = 0.5  # a far weight bound above this gives no bound (eps would be >= log(2) / beta)
CAPSULE_R = 0.01  # [m] the segments one walk serves: both ends within this of its axis
CURVATURE_EPS = 1e-4  # [m] the far splats' share of the bound the reach is chosen for (BACKUP_TOL is 2 mm)
H_PAD = 0.05  # [m] above the query's ends: the values of h_s the reach is chosen for
REACH_MAX = 1.5  # [m] a longer reach (a very sparse map or a very high query) is not walked: no bound
# cap[...]: the capsule kept between calls (one per barrier: shared.safety.curvature.CurvatureCapsules)
# The weighted bound's levels: m_k = beta THR_FACTORS[k] (1 to ~11 beta, 2^(1/4) apart: within 5% of the best
# level on indoor_500k's tail states, /tmp experiment of stop 49); cap[CAP_TAB + k] = T_k (module docstring)
N_THR = 16
THR_FACTORS = 2.0 ** (np.arange(N_THR) / 4.0)
CAP_VALID, CAP_A, CAP_B, CAP_HI, CAP_M, CAP_LOG_FAR, CAP_WALKS, CAP_HITS, CAP_G = 0, 1, 4, 7, 8, 9, 10, 11, 12
CAP_TAB = 13
CAP_SIZE = CAP_TAB + N_THR


@numba.njit(cache=True, inline="always")
def _lambda_min_lower(xx: float, xy: float, xz: float, yy: float, yz: float, zz: float, lam_max: float) -> float:
    """A lower bound of the least eigenvalue of the covariance: det / lambda_max^2 (lambda_mid <= lambda_max),
    with det less the rounding bound of its six products (each within a few ulps: 1e-14 of their absolute
    sum covers it); 0 when nothing positive is certain."""
    p1, p2, p3 = xx * yy * zz, 2.0 * xy * yz * xz, xx * yz * yz
    p4, p5 = yy * xz * xz, zz * xy * xy
    det = p1 + p2 - p3 - p4 - p5
    err = 1e-14 * (abs(p1) + abs(p2) + abs(p3) + abs(p4) + abs(p5))
    return max(det - err, 0.0) / (lam_max * lam_max)


@numba.njit(cache=True)
def _segment_walk(a0: float, a1: float, a2: float, b0: float, b1: float, b2: float, r_c: float,
                  reach: float, curvature: bool, c: float, beta: float,
                  cls_lo: np.ndarray, cls_cell: np.ndarray, cls_dims: np.ndarray,  # [K, 3], [K], [K, 3]
                  cls_off: np.ndarray, cls_smax: np.ndarray,  # [K], [K]
                  cell_start: np.ndarray, data: np.ndarray, var: np.ndarray,  # CSR, [N, 9], [N]
                  s_geo: np.ndarray,  # [N] the largest scale per row
                  r_v: float, tab: np.ndarray) -> tuple[float, int, float]:  # [N_THR], written with `curvature`
    """The one walk over the splats near the capsule of radius r_c around the axis [a, b] (class k: centre
    within R_k = reach + c s_max,k + r_c of the axis): (M, n_near, t_max) with t_max >= c sqrt(A_i) / D_i
    for every splat (D_i = dist(mu_i, axis) - r_c <= |mu_i - q| for q in the capsule; the far ones of
    class k have D_i >= reach + c s_max,k, so c s_max,k / (reach + c s_max,k) bounds them), so
    |grad rho_i| <= sqrt(1 + t_max^2) there; and, with `curvature`, M = max over the near splats of
    (K_i + beta (1 + t_i^2)) (module docstring; 0 without) and tab[k] = T_k >= sum over the near splats of
    exp(-beta rho_lb,i) (m_i - beta THR_FACTORS[k])^+, rho_lb,i <= rho_i on the capsule. t_max = inf when a
    centre lies within r_c of the axis, or (curvature) s has no positive lower bound there: the walk stops
    (M = inf)."""
    ux, uy, uz = b0 - a0, b1 - a1, b2 - a2
    L = math.sqrt(ux * ux + uy * uy + uz * uz)
    if L > 0.0:
        ux, uy, uz = ux / L, uy / L, uz / L
    m0, m1, m2 = 0.5 * (a0 + b0), 0.5 * (a1 + b1), 0.5 * (a2 + b2)
    half = 0.5 * L + r_c  # the farthest a point of the capsule is from its midpoint
    big_m = 0.0
    n_near = 0
    t_all = 0.0
    if curvature:
        tab[:] = 0.0
    for k in range(cls_lo.shape[0]):
        cs = c * cls_smax[k] * (1.0 + 1e-9)
        t_all = max(t_all, cs / (reach + cs))  # the far splats of class k: |mu_i - q| >= R - r_c = reach + cs
        R = reach + cs + r_c
        R2 = R * R
        d1, d2 = cls_dims[k, 1], cls_dims[k, 2]
        ix0, ix1, iy0, iy1, iz0, iz1 = _cell_box(min(a0, b0), max(a0, b0), min(a1, b1), max(a1, b1), min(a2, b2),
                                                 max(a2, b2), R, cls_lo[k, 0], cls_lo[k, 1], cls_lo[k, 2],
                                                 cls_cell[k], cls_dims[k, 0], d1, d2)
        for ix in range(ix0, ix1 + 1):
            for iy in range(iy0, iy1 + 1):
                base = cls_off[k] + (ix * d1 + iy) * d2
                for j in range(cell_start[base + iz0], cell_start[base + iz1 + 1]):
                    D2 = _seg_dist2(data[j, 0], data[j, 1], data[j, 2], a0, a1, a2, ux, uy, uz, L)
                    if not D2 < R2:
                        continue
                    n_near += 1
                    D = (math.sqrt(D2) - r_c) * (1.0 - 1e-12)  # <= |mu_i - q| for every q of the capsule
                    if not D > 0.0:
                        return np.inf, n_near, np.inf
                    lam = s_geo[j] * s_geo[j] * (1.0 + 1e-9)  # >= lambda_max(Sigma_i)
                    t = c * math.sqrt(lam + var[j]) * (1.0 + 1e-12) / D
                    t_all = max(t_all, t)
                    if not curvature:
                        continue
                    sl = math.sqrt(lam)
                    w0, w1, w2 = data[j, 0] - m0, data[j, 1] - m1, data[j, 2] - m2
                    q = (data[j, 3] * w0 * w0 + data[j, 6] * w1 * w1 + data[j, 8] * w2 * w2
                         + 2.0 * (data[j, 4] * w0 * w1 + data[j, 5] * w0 * w2 + data[j, 7] * w1 * w2))
                    s_c = math.sqrt(max(q / (w0 * w0 + w1 * w1 + w2 * w2), 0.0) + var[j])
                    s_mid = s_c * (1.0 - 1e-9)
                    s_lb = max(s_mid - sl * half / D, math.sqrt(var[j]) * (1.0 - 1e-9))
                    if s_lb < 0.5 * s_mid:  # the Lipschitz bound is weak (a flat splat seen face-on): its thickness
                        lam_min = _lambda_min_lower(data[j, 3], data[j, 4], data[j, 5], data[j, 6], data[j, 7],
                                                    data[j, 8], lam)
                        s_lb = max(s_lb, math.sqrt(lam_min + var[j]) * (1.0 - 1e-9))
                    if not s_lb > 0.0:
                        return np.inf, n_near, np.inf
                    kk = c * (lam / (D * D * s_lb) + 3.0 * sl / (D * D))
                    m_i = (kk + beta * (1.0 + t * t)) * (1.0 + 1e-9)
                    big_m = max(big_m, m_i)
                    # rho_i >= D - c s_ub - r_v on the capsule (s_ub: s at the midpoint plus the Lipschitz bound,
                    # or sqrt(A_i)); exp rounded up, the sum's rounding covered at the end
                    s_ub = min(math.sqrt(lam + var[j]), s_c * (1.0 + 1e-9) + sl * half / D) * (1.0 + 1e-9)
                    e = math.exp(-beta * (D - c * s_ub - r_v)) * (1.0 + 1e-12)
                    for q_k in range(N_THR):
                        over = m_i - beta * THR_FACTORS[q_k]
                        if over <= 0.0:
                            break  # the levels rise: none above this one is exceeded
                        tab[q_k] += e * over
    if curvature:
        for q_k in range(N_THR):
            tab[q_k] *= 1.0 + 1e-9  # the rounding of the sums (n_near ~ 1e3-1e4 terms of ~1 ulp each)
    return big_m, n_near, t_all


@numba.njit(cache=True)
def _segment_curvature(a0: float, a1: float, a2: float, b0: float, b1: float, b2: float, r_c: float,
                       reach: float, c: float, r_v: float, beta: float, n_total: int,
                       cls_lo: np.ndarray, cls_cell: np.ndarray, cls_dims: np.ndarray,  # [K, 3], [K], [K, 3]
                       cls_off: np.ndarray, cls_smax: np.ndarray,  # [K], [K]
                       cell_start: np.ndarray, data: np.ndarray, var: np.ndarray,  # CSR, [N, 9], [N]
                       s_geo: np.ndarray,  # [N] the largest scale per row
                       tab: np.ndarray) -> tuple[float, float, int, float]:  # [N_THR], written
    """(M, log_far, n_near, G) for every point within r_c of the axis [a, b] (module docstring):
    h_near'' >= -M there, S_far <= exp(log_far), and |grad h_s| <= G at every level (as
    SafetyBarrier.segment_gradient_bound); tab: the weighted bound's T_k (`weighted_m`). M = inf (no
    bound) when a centre lies within r_c of the axis (G = inf too), when s has no positive lower bound
    there (G = inf: the walk stopped), or when no splat is near."""
    big_m, n_near, t_all = _segment_walk(a0, a1, a2, b0, b1, b2, r_c, reach, True, c, beta, cls_lo, cls_cell,
                                         cls_dims, cls_off, cls_smax, cell_start, data, var, s_geo, r_v, tab)
    if not t_all < np.inf:
        return np.inf, 0.0, n_near, np.inf
    g_all = math.sqrt(1.0 + t_all * t_all) * (1.0 + 1e-12)
    if n_near == 0:
        return np.inf, 0.0, 0, g_all
    log_far = math.log(float(max(n_total, 1))) - beta * (reach - r_v) + 1e-9
    return big_m, log_far, n_near, g_all


@numba.njit(cache=True)
def _segment_slope(a0: float, a1: float, a2: float, b0: float, b1: float, b2: float, reach: float, c: float,
                   cls_lo: np.ndarray, cls_cell: np.ndarray, cls_dims: np.ndarray,  # [K, 3], [K], [K, 3]
                   cls_off: np.ndarray, cls_smax: np.ndarray,  # [K], [K]
                   cell_start: np.ndarray, data: np.ndarray, var: np.ndarray,  # CSR, [N, 9], [N]
                   s_geo: np.ndarray) -> float:  # [N] the largest scale per row
    """t_max >= c sqrt(A_i) / D_i over every splat, D_i its centre's distance to the segment [a, b] and
    A_i = lambda_max(Sigma_i) + sigma_i^2, so |grad rho_i| <= sqrt(1 + t_max^2) on the whole segment
    (SafetyBarrier.segment_gradient_bound): _segment_walk on the segment itself (r_c = 0), without the
    curvature. inf when a centre lies on the segment."""
    t: float = _segment_walk(a0, a1, a2, b0, b1, b2, 0.0, reach, False, c, 0.0, cls_lo, cls_cell, cls_dims, cls_off,
                             cls_smax, cell_start, data, var, s_geo, 0.0, np.empty(0))[2]  # no table
    return t


@numba.njit(cache=True, inline="always")
def _to_axis(q0: float, q1: float, q2: float, cap: np.ndarray) -> float:
    """The distance from q to the capsule's axis [cap[CAP_A:CAP_A+3], cap[CAP_B:CAP_B+3]]."""
    a0, a1, a2 = cap[CAP_A], cap[CAP_A + 1], cap[CAP_A + 2]
    u0, u1, u2 = cap[CAP_B] - a0, cap[CAP_B + 1] - a1, cap[CAP_B + 2] - a2
    L = math.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
    if L > 0.0:
        u0, u1, u2 = u0 / L, u1 / L, u2 / L
    return math.sqrt(_seg_dist2(q0, q1, q2, a0, a1, a2, u0, u1, u2, L))


@numba.njit(cache=True)
def capsule_gradient(a0: float, a1: float, a2: float, b0: float, b1: float, b2: float, cap: np.ndarray) -> float:
    """The kept capsule's bound on |grad h_s| (at every level) when the segment [a, b] lies in it, else inf
    (the caller walks: SafetyBarrier.segment_gradient_bound)."""
    if cap[CAP_VALID] > 0.0 and _to_axis(a0, a1, a2, cap) <= CAPSULE_R and _to_axis(b0, b1, b2, cap) <= CAPSULE_R:
        g: float = cap[CAP_G]
        return g
    return np.inf


@numba.njit(cache=True)
def reach_for(h: float, r_v: float, beta: float, n_total: int) -> float:
    """The walk's reach: the far splats (rho >= reach - r_v) weigh <= CURVATURE_EPS beta of the sum wherever
    h_s <= h: N exp(-beta (reach - r_v - h)) <= CURVATURE_EPS beta."""
    return r_v + max(h, 0.0) + (math.log(float(max(n_total, 1))) - math.log(CURVATURE_EPS * beta)) / beta


@numba.njit(cache=True)
def _capsule_bound(a0: float, a1: float, a2: float, b0: float, b1: float, b2: float, h_hi: float,
                   cap: np.ndarray,  # [CAP_SIZE], read and written
                   c: float, r_v: float, beta: float, n_total: int,
                   cls_lo: np.ndarray, cls_cell: np.ndarray, cls_dims: np.ndarray, cls_off: np.ndarray,
                   cls_smax: np.ndarray, cell_start: np.ndarray, data: np.ndarray, var: np.ndarray,
                   s_geo: np.ndarray) -> tuple[float, float]:
    """(M, log_far) for the segment [a, b] whose values reach h_hi at most at its ends: the kept capsule's
    when both ends lie within CAPSULE_R of its axis and h_hi is within what its reach was chosen for, else
    a new walk on [a, b] (kept in cap). (inf, 0): no bound. The reach: the far splats (rho >= reach - r_v)
    weigh <= CURVATURE_EPS beta of the sum wherever h_s <= h_hi + H_PAD."""
    if not (math.isfinite(a0 + a1 + a2 + b0 + b1 + b2) and math.isfinite(h_hi)):
        return np.inf, 0.0
    if (cap[CAP_VALID] > 0.0 and h_hi <= cap[CAP_HI] and _to_axis(a0, a1, a2, cap) <= CAPSULE_R
            and _to_axis(b0, b1, b2, cap) <= CAPSULE_R):
        cap[CAP_HITS] += 1.0
        return cap[CAP_M], cap[CAP_LOG_FAR]
    hi = h_hi + H_PAD
    reach = reach_for(hi, r_v, beta, n_total)
    if reach > REACH_MAX:
        return np.inf, 0.0
    big_m, log_far, _, g_all = _segment_curvature(a0, a1, a2, b0, b1, b2, CAPSULE_R, reach, c, r_v, beta, n_total,
                                                  cls_lo, cls_cell, cls_dims, cls_off, cls_smax, cell_start, data, var,
                                                  s_geo, cap[CAP_TAB:CAP_TAB + N_THR])
    cap[CAP_A], cap[CAP_A + 1], cap[CAP_A + 2], cap[CAP_B], cap[CAP_B + 1], cap[CAP_B + 2] = a0, a1, a2, b0, b1, b2
    cap[CAP_HI], cap[CAP_M], cap[CAP_LOG_FAR], cap[CAP_G], cap[CAP_VALID] = hi, big_m, log_far, g_all, 1.0
    cap[CAP_WALKS] += 1.0
    return big_m, log_far


@numba.njit(cache=True, inline="always")
def _far_eps(h_a: float, h_b: float, w: float, log_far: float, g_all: float, beta: float) -> float:
    """eps >= h_near - h_s on an interval of width w with upper values h_a, h_b at its ends (module
    docstring); inf when the far weight cannot be bounded below W_MAX."""
    x = log_far + beta * (0.5 * (h_a + h_b + g_all * w))
    if not x < math.log(W_MAX):
        return np.inf
    big_w = math.exp(x) * (1.0 + 1e-12)
    return -math.log1p(-big_w) / beta * (1.0 + 1e-9) + 1e-15


@numba.njit(cache=True, inline="always")
def _weighted_m(big_m: float, tab: np.ndarray, h_near_up: float, beta: float) -> float:
    """M_w >= sum_i w_i m_i wherever h_near <= h_near_up (module docstring): min(M, min_k m_k + e^(beta
    h_near_up) T_k), each w_i = exp(-beta (rho_i - h_near)) <= exp(-beta (rho_lb,i - h_near_up))."""
    scale = math.exp(beta * h_near_up) * (1.0 + 1e-12)
    best = big_m
    if not scale < math.inf:  # (h_up this high gives no far-part bound either: the callers stop before)
        return best
    for k in range(N_THR):
        best = min(best, (beta * THR_FACTORS[k] + tab[k] * scale) * (1.0 + 1e-12))
    return best


@numba.njit(cache=True, inline="always")
def _curvature_lower(lo_a: float, lo_b: float, h_a: float, h_b: float, w: float, big_m: float, log_far: float,
                     g_all: float, beta: float, tab: np.ndarray) -> float:
    """The certified lower bound of h_s on the interval (module docstring); -inf without one."""
    if not (big_m < np.inf and g_all < np.inf):
        return -np.inf
    eps = _far_eps(h_a, h_b, w, log_far, g_all, beta)
    if not eps < np.inf:
        return -np.inf
    m_w = _weighted_m(big_m, tab, 0.5 * (h_a + h_b + g_all * w) + eps, beta)
    return min(lo_a, lo_b) - m_w * (w * w) * 0.125 * (1.0 + 1e-12) - eps


@numba.njit(cache=True, inline="always")
def _curvature_pieces(lo_a: float, lo_b: float, h_a: float, h_b: float, w: float, big_m: float, log_far: float,
                      g_all: float, beta: float, target: float, tab: np.ndarray) -> float:
    """Pieces the curvature bound asks for on the interval (as many that each would pass with the
    ends' lower value and the whole interval's M_w: a guess for the split, the bound decides at the next
    round); inf: none."""
    if not (big_m < np.inf and g_all < np.inf):
        return np.inf
    eps = _far_eps(h_a, h_b, w, log_far, g_all, beta)
    room = min(lo_a, lo_b) - target - eps
    if not room > 0.0:
        return np.inf
    m_w = _weighted_m(big_m, tab, 0.5 * (h_a + h_b + g_all * w) + eps, beta)
    return math.ceil(min(w * math.sqrt(m_w / (8.0 * room)), 1e9))


@numba.njit(cache=True)
def curvature_lower(lo_a: float, lo_b: float, h_a: float, h_b: float, w: float, big_m: float, log_far: float,
                    g_all: float, beta: float, tab: np.ndarray) -> float:
    """_curvature_lower for Python callers (backup_segment's loop: the same machine code, the same bits)."""
    return _curvature_lower(lo_a, lo_b, h_a, h_b, w, big_m, log_far, g_all, beta, tab)


@numba.njit(cache=True)
def curvature_pieces(lo_a: float, lo_b: float, h_a: float, h_b: float, w: float, big_m: float, log_far: float,
                     g_all: float, beta: float, target: float, tab: np.ndarray) -> float:
    """_curvature_pieces for Python callers."""
    return _curvature_pieces(lo_a, lo_b, h_a, h_b, w, big_m, log_far, g_all, beta, target, tab)


@numba.njit(cache=True)
def weighted_m(big_m: float, tab: np.ndarray, h_near_up: float, beta: float) -> float:
    """_weighted_m for Python callers (the tests)."""
    return _weighted_m(big_m, tab, h_near_up, beta)
