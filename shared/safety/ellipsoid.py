"""Exact distance from a point to ellipsoids (the geometry of the ground-truth contact check).

A splat is taken as the solid k-sigma ellipsoid
    E_i = {c_i + R_i x : sum_j (x_j / e_ij)^2 <= 1},   e_i = k_sigma * scales_i,
with k_sigma = 1 by default (SAFER-Splat uses radii = exp(log-scales), i.e. 1 sigma).

Distance: D. Eberly, "Distance from a Point to an Ellipse, an Ellipsoid, or a
Hyperellipsoid" (robust bisection). In the ellipsoid frame, with the axes sorted
e0 >= e1 >= e2 and the query reflected into the first octant (y >= 0), the closest
point is x_j = r_j y_j / (s + r_j), r_j = (e_j / e2)^2, where s is the unique root in
(z2 - 1, inf) of the decreasing function
    G(s) = sum_j (r_j z_j / (s + r_j))^2 - 1,      z_j = y_j / e_j,
bracketed by [z2 - 1, |r * z| - 1] outside (G(0) > 0) and [z2 - 1, 0] inside.
(In unnormalised form t = s e2^2 is the Lagrange multiplier: x_j = e_j^2 y_j / (t + e_j^2).)
Points with y2 = 0 take Eberly's special branches (the inner ridge closed form, else the
2D ellipse problem in the (y0, y1) plane), so points inside, on the mid-planes and at
the centre are exact too.

The signed distance is negative inside. `ellipsoid_distance` is float64 numpy, vectorised
over M point/ellipsoid pairs; `_signed_distance_one` is the same computation for one pair in
one numba call (the kernel of shared.safety.contact.GroundTruthContact, tested against the
numpy path). shared.safety.safersplat uses the sorted frames and `eberly_sorted` with a fixed
number of halvings.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

DEFAULT_K_SIGMA = 1.0  # splat ellipsoid = 1-sigma surface, as SAFER-Splat
_MAX_BISECT = 2200  # enough for any double bracket (Eberly: ~1100 for float64)


def _bisect_root(r: np.ndarray, z: np.ndarray, g: np.ndarray, n_iter: int | None) -> np.ndarray:
    """Root s of sum_j (r_j z_j / (s + r_j))^2 = 1, r[:, -1] == 1, z[:, -1] > 0.

    r, z: [M, K]; g: [M] = |z|^2 - 1 (sign selects the bracket). n_iter None: to
    convergence (interval stops shrinking in float64); else exactly n_iter halvings
    (SAFER-Splat uses 25). Returns s [M] (the last midpoint, as Eberly).
    """
    n = r * z
    s0 = z[:, -1] - 1.0
    s1 = np.where(g < 0.0, 0.0, np.sqrt(np.einsum("mk,mk->m", n, n)) - 1.0)
    if n_iter is not None:
        return _bisect_fixed(np.ascontiguousarray(r.T), np.ascontiguousarray(n.T), s0, s1, int(n_iter))
    s: np.ndarray = 0.5 * (s0 + s1)
    active = np.arange(s.shape[0])
    for i in range(_MAX_BISECT):
        if active.size == 0:
            break
        a0, a1 = s0[active], s1[active]
        sm = 0.5 * (a0 + a1)
        ratio = n[active] / (sm[:, None] + r[active])
        gm = np.einsum("mk,mk->m", ratio, ratio) - 1.0
        s[active] = sm
        done = (sm == a0) | (sm == a1) | (gm == 0.0)
        s0[active] = np.where(gm > 0.0, sm, a0)
        s1[active] = np.where(gm < 0.0, sm, a1)
        if (i & 7) == 7:
            active = active[~done]
    return s


def _bisect_fixed(rT: np.ndarray, nT: np.ndarray, s0: np.ndarray, s1: np.ndarray, n_iter: int) -> np.ndarray:
    """n_iter halvings on contiguous columns, in place (the per-step SAFER-Splat path)."""
    k = rT.shape[0]
    s: np.ndarray = 0.5 * (s0 + s1)
    g = np.empty_like(s)
    tmp = np.empty_like(s)
    for _ in range(n_iter):
        np.add(s0, s1, out=s)
        s *= 0.5
        g.fill(-1.0)
        for j in range(k):
            if j == k - 1:
                np.add(s, 1.0, out=tmp)  # r_last == 1
            else:
                np.add(s, rT[j], out=tmp)
            np.divide(nT[j], tmp, out=tmp)
            tmp *= tmp
            g += tmp
        # g == 0 keeps both ends: the bracket stays, s is the root
        np.copyto(s0, s, where=g > 0.0)
        np.copyto(s1, s, where=g < 0.0)
    return s


@dataclass(frozen=True)
class SortedFrame:
    """Query points in each ellipsoid's sorted, reflected frame.

    Q maps sorted-frame vectors to the world: world = Q @ local. y = Q^T (p - c) >= 0,
    e sorted descending.
    """

    Q: np.ndarray  # [M, 3, 3] orthogonal (columns: rotation axes, permuted, signed)
    y: np.ndarray  # [M, 3] >= 0
    e: np.ndarray  # [M, 3] semi-axes, e0 >= e1 >= e2 > 0


def sorted_frames(points: np.ndarray, centres: np.ndarray, rotations: np.ndarray,
                  radii: np.ndarray) -> SortedFrame:
    """points: [M, 3] or [3] (broadcast); centres: [M, 3]; rotations: [M, 3, 3]
    (columns = principal axes); radii: [M, 3] semi-axes (> 0)."""
    centres = np.asarray(centres, dtype=np.float64)
    rotations = np.asarray(rotations, dtype=np.float64)
    radii = np.asarray(radii, dtype=np.float64)
    if centres.ndim != 2 or centres.shape[1] != 3:
        raise ValueError(f"centres: expected shape [M, 3], got {list(centres.shape)}")
    m = centres.shape[0]
    if rotations.shape != (m, 3, 3):
        raise ValueError(f"rotations: expected shape [{m}, 3, 3], got {list(rotations.shape)}")
    if radii.shape != (m, 3):
        raise ValueError(f"radii: expected shape [{m}, 3], got {list(radii.shape)}")
    if m and not (radii > 0).all():
        raise ValueError("radii: expected positive semi-axes")
    d = np.asarray(points, dtype=np.float64) - centres  # [M, 3]
    local = np.einsum("mji,mj->mi", rotations, d)
    order = np.argsort(-radii, axis=1, kind="stable")
    e = np.take_along_axis(radii, order, axis=1)
    yl = np.take_along_axis(local, order, axis=1)
    sgn = np.where(yl < 0.0, -1.0, 1.0)
    Q = np.take_along_axis(rotations, order[:, None, :], axis=2) * sgn[:, None, :]
    return SortedFrame(Q=Q, y=np.abs(yl), e=e)


def eberly_sorted(y: np.ndarray, e: np.ndarray,  # [M, 3] each
                  n_iter: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Closest point on the ellipsoid surface, sorted frame (y >= 0, e descending).

    y, e: [M, 3]. Returns (x [M, 3] closest surface point, s [M] Eberly root, NaN where a
    special branch gave the point in closed form, inside [M] bool, dist [M] >= 0).
    """
    y = np.asarray(y, dtype=np.float64)
    e = np.asarray(e, dtype=np.float64)
    m = y.shape[0]
    x = np.empty_like(y)
    s = np.full(m, np.nan)
    z = y / e
    g = np.einsum("mk,mk->m", z, z) - 1.0
    inside = g < 0.0

    # branch A: y2 > 0 (any y0, y1 >= 0; zero entries drop out of G exactly). A y2 so small that
    # z2 - 1 rounds to -1 goes to branch B: the bracket's s0 + r2 would be 0 and x2 = y2 / 0 = inf
    # (a splat that far, it would drop out of the minimum: a distance overestimated); on the plane
    # to within float64, its distance is branch B's to O(y2)
    a = (y[:, 2] > 0.0) & (g != 0.0) & (z[:, 2] - 1.0 > -1.0)
    if a.any():
        r = (e[a] / e[a, 2:3]) ** 2
        sa = _bisect_root(r, z[a], g[a], n_iter)
        x[a] = r * y[a] / (sa[:, None] + r)
        s[a] = sa
    on = g == 0.0
    x[on] = y[on]

    # branch B: y2 == 0 (mid-plane of the smallest axis), or within float64 of it (above)
    b = ~a & ~on
    if b.any():
        yb, eb = y[b], e[b]
        xb = np.zeros_like(yb)
        d0 = eb[:, 0] ** 2 - eb[:, 2] ** 2
        d1 = eb[:, 1] ** 2 - eb[:, 2] ** 2
        n0 = eb[:, 0] * yb[:, 0]
        n1 = eb[:, 1] * yb[:, 1]
        with np.errstate(divide="ignore", invalid="ignore"):
            xd0 = np.where(d0 > 0, n0 / d0, np.inf)
            xd1 = np.where(d1 > 0, n1 / d1, np.inf)
            disc = 1.0 - xd0 ** 2 - xd1 ** 2
        ridge = (n0 < d0) & (n1 < d1) & (disc > 0.0)
        xb[ridge, 0] = eb[ridge, 0] * xd0[ridge]
        xb[ridge, 1] = eb[ridge, 1] * xd1[ridge]
        xb[ridge, 2] = eb[ridge, 2] * np.sqrt(disc[ridge])
        # else: x2 = 0, 2D ellipse (e0, e1) at (y0, y1)
        two = ~ridge
        if two.any():
            y2d, e2d = yb[two, :2], eb[two, :2]
            x2d = np.zeros_like(y2d)
            z2d = y2d / e2d
            g2d = np.einsum("mk,mk->m", z2d, z2d) - 1.0
            c = (y2d[:, 1] > 0.0) & (g2d != 0.0) & (z2d[:, 1] - 1.0 > -1.0)  # (as branch A's y2)
            if c.any():
                r2 = (e2d[c] / e2d[c, 1:2]) ** 2
                sc = _bisect_root(r2, z2d[c], g2d[c], n_iter)
                x2d[c] = r2 * y2d[c] / (sc[:, None] + r2)
            x2d[g2d == 0.0] = y2d[g2d == 0.0]
            dd = ~c & (g2d != 0.0)
            if dd.any():
                ed, yd = e2d[dd], y2d[dd]
                den = ed[:, 0] ** 2 - ed[:, 1] ** 2
                num = ed[:, 0] * yd[:, 0]
                inner = num < den
                with np.errstate(divide="ignore", invalid="ignore"):
                    x0 = np.where(inner, ed[:, 0] * num / np.where(den > 0, den, 1.0), ed[:, 0])
                x1 = np.where(inner, ed[:, 1] * np.sqrt(np.maximum(0.0, 1.0 - (x0 / ed[:, 0]) ** 2)), 0.0)
                x2d[dd] = np.stack([x0, x1], axis=1)
            xb[two, :2] = x2d
        x[b] = xb
    dist = np.sqrt(np.einsum("mk,mk->m", y - x, y - x))
    return x, s, inside, dist


@dataclass(frozen=True)
class EllipsoidDistance:
    signed: np.ndarray  # [M] signed distance to the surface [m], negative inside
    closest: np.ndarray  # [M, 3] closest surface point, world frame


def ellipsoid_distance(points: np.ndarray, centres: np.ndarray, rotations: np.ndarray,
                       radii: np.ndarray, n_iter: int | None = None) -> EllipsoidDistance:
    """Signed distance and closest point from points [M, 3] (or one [3]) to M ellipsoids.

    centres: [M, 3]; rotations: [M, 3, 3] (columns = axes); radii: [M, 3] semi-axes.
    n_iter: bisection halvings (None: to float64 convergence).
    """
    fr = sorted_frames(points, centres, rotations, radii)
    x, _, inside, dist = eberly_sorted(fr.y, fr.e, n_iter)
    closest = np.asarray(centres, dtype=np.float64) + np.einsum("mij,mj->mi", fr.Q, x)
    return EllipsoidDistance(signed=np.where(inside, -dist, dist), closest=closest)


def splat_radii(scales: np.ndarray, k_sigma: float = DEFAULT_K_SIGMA) -> np.ndarray:
    """k-sigma semi-axes [N, 3] from std-devs [N, 3]."""
    if not (np.isfinite(k_sigma) and k_sigma > 0):
        raise ValueError(f"k_sigma: expected a positive number, got {k_sigma}")
    return k_sigma * np.asarray(scales, dtype=np.float64)


@njit(cache=True, nogil=True, error_model="numpy")  # x / 0 -> inf or nan, as numpy
def _bisect_one(r: np.ndarray, z: np.ndarray, k: int, g: float) -> float:
    """_bisect_root (to convergence) for one pair: r, z [3] of which the first k are used,
    r[k-1] == 1. The same steps as the vectorised loop (its `done` test every 8 halvings)."""
    n = np.empty(3)
    nn = 0.0
    for j in range(k):
        n[j] = r[j] * z[j]
        nn += n[j] * n[j]
    s0 = z[k - 1] - 1.0
    s1 = 0.0 if g < 0.0 else math.sqrt(nn) - 1.0
    s = 0.5 * (s0 + s1)
    for i in range(_MAX_BISECT):
        sm = 0.5 * (s0 + s1)
        gm = 0.0
        for j in range(k):
            ratio = n[j] / (sm + r[j])
            gm += ratio * ratio
        gm -= 1.0
        s = sm
        done = sm == s0 or sm == s1 or gm == 0.0
        a0, a1 = s0, s1
        s0 = sm if gm > 0.0 else a0
        s1 = sm if gm < 0.0 else a1
        if (i & 7) == 7 and done:
            break
    return float(s)


@njit(cache=True, nogil=True, error_model="numpy")  # x / 0 -> inf or nan, as numpy
def _signed_distance_one(p0: float, p1: float, p2: float, mean: np.ndarray, quat: np.ndarray,
                         log_scale: np.ndarray, k_sigma: float) -> float:
    """The signed distance of shared.safety.contact.GroundTruthContact.signed_distances for one
    splat (its float32 columns), computed as ellipsoid_distance does (sorted frame, Eberly's branches), in one
    compiled call that holds no GIL. (np.float64, not float(): numba keeps a float32's float()
    in float32, and math.exp of it was float32-exact only.)"""
    qw, qx, qy, qz = np.float64(quat[0]), np.float64(quat[1]), np.float64(quat[2]), np.float64(quat[3])
    qn = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    w, x, y, z = qw / qn, qx / qn, qy / qn, qz / qn
    R = np.empty((3, 3))
    R[0, 0], R[0, 1], R[0, 2] = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
    R[1, 0], R[1, 1], R[1, 2] = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
    R[2, 0], R[2, 1], R[2, 2] = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
    d0, d1, d2 = p0 - np.float64(mean[0]), p1 - np.float64(mean[1]), p2 - np.float64(mean[2])
    local = np.empty(3)
    radii = np.empty(3)
    for i in range(3):
        local[i] = R[0, i] * d0 + R[1, i] * d1 + R[2, i] * d2
        radii[i] = k_sigma * math.exp(np.float64(log_scale[i]))
    order = np.arange(3)  # a stable sort, descending radii (argsort(-radii, kind="stable"))
    for i in range(1, 3):
        j = i
        while j > 0 and -radii[order[j]] < -radii[order[j - 1]]:
            order[j], order[j - 1] = order[j - 1], order[j]
            j -= 1
    e = np.empty(3)
    yv = np.empty(3)
    zv = np.empty(3)
    g = 0.0
    for i in range(3):
        e[i] = radii[order[i]]
        yv[i] = abs(local[order[i]])
        zv[i] = yv[i] / e[i]
        g += zv[i] * zv[i]
    g -= 1.0
    xv = np.zeros(3)
    r = np.empty(3)
    if g == 0.0:
        xv[:] = yv
    elif yv[2] > 0.0 and zv[2] - 1.0 > -1.0:  # branch A (a y2 within float64 of 0: branch B)
        for i in range(3):
            r[i] = (e[i] / e[2]) ** 2
        sa = _bisect_one(r, zv, 3, g)
        for i in range(3):
            xv[i] = r[i] * yv[i] / (sa + r[i])
    else:  # branch B: y2 == 0, or within float64 of it
        dd0 = e[0] ** 2 - e[2] ** 2
        dd1 = e[1] ** 2 - e[2] ** 2
        n0 = e[0] * yv[0]
        n1 = e[1] * yv[1]
        xd0 = n0 / dd0 if dd0 > 0 else math.inf
        xd1 = n1 / dd1 if dd1 > 0 else math.inf
        disc = 1.0 - xd0 ** 2 - xd1 ** 2
        if n0 < dd0 and n1 < dd1 and disc > 0.0:  # the inner ridge
            xv[0], xv[1], xv[2] = e[0] * xd0, e[1] * xd1, e[2] * math.sqrt(disc)
        else:  # x2 = 0: the ellipse (e0, e1) at (y0, y1)
            z2 = np.empty(3)
            z2[0], z2[1] = yv[0] / e[0], yv[1] / e[1]
            g2 = z2[0] * z2[0] + z2[1] * z2[1] - 1.0
            if g2 == 0.0:
                xv[0], xv[1] = yv[0], yv[1]
            elif yv[1] > 0.0 and z2[1] - 1.0 > -1.0:
                r[0], r[1] = (e[0] / e[1]) ** 2, (e[1] / e[1]) ** 2
                sc = _bisect_one(r, z2, 2, g2)
                xv[0], xv[1] = r[0] * yv[0] / (sc + r[0]), r[1] * yv[1] / (sc + r[1])
            else:
                den = e[0] ** 2 - e[1] ** 2
                num = e[0] * yv[0]
                if num < den:
                    x0 = e[0] * num / (den if den > 0 else 1.0)
                    xv[0], xv[1] = x0, e[1] * math.sqrt(max(0.0, 1.0 - (x0 / e[0]) ** 2))
                else:
                    xv[0], xv[1] = e[0], 0.0
    dist = 0.0
    for i in range(3):
        dist += (yv[i] - xv[i]) * (yv[i] - xv[i])
    dist = math.sqrt(dist)
    return -dist if g < 0.0 else dist

