"""numba scalar kernels of the tight risk (shared.safety.risk_tight; docs/design/maths.md
"Tight risk"): one splat, one point, no allocation, for a barrier kernel to call per evaluated
splat. The eigenframes are computed once per map (`tight_frames`): the rotation R [N, 3, 3] and
the squared semi-axes e2 = k^2 lambda [N, 3] of E_k(Sigma + sigma^2 I).

tight_rho(p, mu, R, e2, r_v, g, H, work, derivatives) returns sd(p, E) - r_v and (with
`derivatives`) writes the gradient into g [3] and the Hessian into H [3, 3]; `work` is the
caller's scratch, `new_work()` ([7, 3, 3]: no allocation inside). The same closed forms as
risk_tight.ellipsoid_signed_distance, tested against it in tests/safety/test_risk_tight_kernels.py
(and at a splat's centre, where both take risk_tight's convention, in tests/safety/test_barrier_centre.py).

Cost, measured once over indoor_100k's splats at one point (load ~4): 0.22 us a splat for the
value, 0.33 us with the derivatives, against 0.009 us for the linearised value. A scalar-local
value-only loop (no arrays but the map's) costs 0.13 us at 3.1 Newton steps a splat: the root's
dependent divisions are the floor, ~12x the linearised term. A barrier would use the tight term
only for the splats whose gain c_eps (s_max - s_min) is worth it (a static per-splat choice:
each rho_i stays smooth and a lower bound).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from shared.osutil import clear_stale_numba_cache
from shared.safety.risk import CENTRE_B2

# numba's cache does not see edits of the modules compiled in here
clear_stale_numba_cache(__file__, ("shared.safety.risk",))

_ITERS = 100


def tight_frames(covs: np.ndarray, pos_var: np.ndarray | None, k: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R [N, 3, 3], e2 [N, 3]) of the ellipsoids E_k(Sigma_i + sigma_i^2 I), float64, C-contiguous."""
    A = np.asarray(covs, dtype=np.float64)
    if pos_var is not None:
        A = A + np.asarray(pos_var, dtype=np.float64)[:, None, None] * np.eye(3)
    lam, R = np.linalg.eigh(A)
    kk = np.broadcast_to(np.asarray(k, dtype=np.float64), (len(lam),))
    return np.ascontiguousarray(R), np.ascontiguousarray(kk[:, None] ** 2 * np.maximum(lam, 0.0))


def new_work() -> np.ndarray:
    """Scratch for tight_rho: [7, 3, 3] float64 (one per thread)."""
    return np.empty((7, 3, 3))


@numba.njit(cache=True)
def _F(y: np.ndarray, e2: np.ndarray, t: float) -> tuple[float, float]:
    f = -1.0
    df = 0.0
    for j in range(3):
        d = e2[j] + t
        num = e2[j] * y[j] * y[j]
        f += num / (d * d)
        df -= 2.0 * num / (d * d * d)
    return f, df


@numba.njit(cache=True)
def tight_rho(p: np.ndarray, mu: np.ndarray, R: np.ndarray, e2: np.ndarray, r_v: float,
              g: np.ndarray, H: np.ndarray, work: np.ndarray, derivatives: bool) -> float:
    """sd(p, E) - r_v for one splat (R [3, 3], e2 [3]); its gradient into g [3], Hessian into H [3, 3]."""
    y = work[0, 0]
    r = work[0, 1]
    den = work[0, 2]
    gy = work[1, 0]
    c = work[1, 1]
    drdy = work[2]
    Hy = work[3]
    for j in range(3):
        y[j] = (R[0, j] * (p[0] - mu[0]) + R[1, j] * (p[1] - mu[1]) + R[2, j] * (p[2] - mu[2]))
    yy = y[0] * y[0] + y[1] * y[1] + y[2] * y[2]
    if yy < CENTRE_B2:  # at the centre: risk_tight's convention, -e_min - |y| (e_min^2 + t would be 0)
        if derivatives:
            g[:] = 0.0
            H[:, :] = 0.0
        return -math.sqrt(min(e2[0], e2[1], e2[2])) - math.sqrt(yy) - r_v
    m2 = 0.0
    lower = -1e300
    e2min = e2[0]
    e2max = e2[0]
    for j in range(3):
        m2 += y[j] * y[j] / e2[j]
        lower = max(lower, abs(y[j]) * math.sqrt(e2[j]) - e2[j])
        e2min = min(e2min, e2[j])
        e2max = max(e2max, e2[j])
    outside = m2 > 1.0
    if outside:
        t = max(lower, 0.0)
        # Newton on psi(t) = F(t)^(-1/2) - 1 (F counts the 1 in): psi is a power mean of the
        # (e2_j + t) with exponent -2, so concave and increasing, and nearly linear far away: from
        # the left of the root the iterates rise monotonically, in a few steps
        for _ in range(_ITERS):
            f, df = _F(y, e2, t)
            if df >= 0.0:
                break
            Fs = f + 1.0
            t_new = max(t + 2.0 * Fs * (1.0 - math.sqrt(Fs)) / df, t)
            if abs(t_new - t) <= 1e-15 * (abs(t) + e2max):
                t = t_new
                break
            t = t_new
    else:
        a = max(lower, -e2min)
        b = 0.0
        for _ in range(80):  # bisection: F(a) >= 0 >= F(b)
            mid = 0.5 * (a + b)
            f, _df = _F(y, e2, mid)
            if f > 0.0:
                a = mid
            else:
                b = mid
        t = 0.5 * (a + b)
    dist2 = 0.0
    for j in range(3):
        den[j] = e2[j] + t
        r[j] = y[j] * t / den[j]
        dist2 += r[j] * r[j]
    sd = math.sqrt(dist2) if outside else -math.sqrt(dist2)
    if not derivatives:
        return sd - r_v
    for j in range(3):
        gy[j] = r[j] / sd
    dFdt = 0.0
    for j in range(3):
        dFdt -= 2.0 * e2[j] * y[j] * y[j] / (den[j] ** 3)
    # dr/dy = diag(t / den) + (e2 y / den^2) dt/dy^T, dt/dy = -(2 e2 y / den^2) / dF/dt
    for j in range(3):
        c[j] = e2[j] * y[j] / (den[j] * den[j])
    for j in range(3):
        for k in range(3):
            drdy[j, k] = c[j] * (-2.0 * c[k] / dFdt)
        drdy[j, j] += t / den[j]
    for j in range(3):
        for k in range(3):
            acc = 0.0
            for i in range(3):
                acc += ((1.0 if i == j else 0.0) - gy[j] * gy[i]) * drdy[i, k]
            Hy[j, k] = acc / sd
    for j in range(3):
        g[j] = R[j, 0] * gy[0] + R[j, 1] * gy[1] + R[j, 2] * gy[2]
    for a_ in range(3):
        for b_ in range(3):
            acc = 0.0
            for j in range(3):
                for k in range(3):
                    acc += R[a_, j] * 0.5 * (Hy[j, k] + Hy[k, j]) * R[b_, k]
            H[a_, b_] = acc
    return sd - r_v
