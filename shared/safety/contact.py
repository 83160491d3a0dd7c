"""Exact distance from a point to ellipsoids, and ground-truth robot-splat contact.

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

The signed distance is negative inside. Everything is float64 numpy, vectorised over
M point/ellipsoid pairs.

`GroundTruthContact` answers "is the robot ball (radius r) touching any splat" exactly,
checking only splats whose centre can matter: sd_i(p) >= |p - c_i| - max_j e_ij, so with
an upper bound U on the minimum (the nearest few centres, exact), only splats with
|p - c_i| <= U + max_j e_ij need the exact distance. Splats are grouped by their largest
radius (factor-2 bins), one KD-tree per group, queried with radius U + (bin's largest).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from shared.maps.splatmap import SplatMap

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
    s = 0.5 * (s0 + s1)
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

    # branch A: y2 > 0 (any y0, y1 >= 0; zero entries drop out of G exactly)
    a = (y[:, 2] > 0.0) & (g != 0.0)
    if a.any():
        r = (e[a] / e[a, 2:3]) ** 2
        sa = _bisect_root(r, z[a], g[a], n_iter)
        x[a] = r * y[a] / (sa[:, None] + r)
        s[a] = sa
    on = g == 0.0
    x[on] = y[on]

    # branch B: y2 == 0 (mid-plane of the smallest axis)
    b = (y[:, 2] == 0.0) & ~on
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
            c = (y2d[:, 1] > 0.0) & (g2d != 0.0)
            if c.any():
                r2 = (e2d[c] / e2d[c, 1:2]) ** 2
                sc = _bisect_root(r2, z2d[c], g2d[c], n_iter)
                x2d[c] = r2 * y2d[c] / (sc[:, None] + r2)
            x2d[g2d == 0.0] = y2d[g2d == 0.0]
            dd = (y2d[:, 1] == 0.0) & (g2d != 0.0)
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


class GroundTruthContact:
    """Exact clearance of a robot ball (radius r_robot) to the k-sigma splat ellipsoids.

    clearance(p) = min_i sd_i(p) - r_robot (negative: in contact), over ALL splats, but
    only splats that could attain the minimum are evaluated (see module docstring).
    """

    def __init__(self, splat_map: SplatMap, r_robot: float, k_sigma: float = DEFAULT_K_SIGMA,
                 n_upper: int = 8) -> None:
        if not (np.isfinite(r_robot) and r_robot >= 0):
            raise ValueError(f"r_robot: expected a non-negative number, got {r_robot}")
        if len(splat_map) == 0:
            raise ValueError("splat_map: expected at least one splat")
        self.r_robot = float(r_robot)
        self.k_sigma = float(k_sigma)
        self.centres = splat_map.means.astype(np.float64)
        self.rotations = splat_map.rotations
        self.radii = splat_radii(splat_map.scales, k_sigma)
        self.n = self.centres.shape[0]
        self.n_upper = min(int(n_upper), self.n)
        rmax = self.radii.max(axis=1)
        self._tree = cKDTree(self.centres)
        lvl = np.floor(np.log2(rmax / rmax.min())).astype(np.int64)
        self._bins: list[tuple[np.ndarray, cKDTree, float]] = []  # (global indices, tree, largest radius in the bin)
        for b in np.unique(lvl):
            idx = np.flatnonzero(lvl == b)
            self._bins.append((idx, cKDTree(self.centres[idx]), float(rmax[idx].max())))

    def signed_distances(self, p: np.ndarray, index: np.ndarray) -> np.ndarray:
        """Signed distance from p [3] (or [len(index), 3]) to the splats `index`."""
        return ellipsoid_distance(p, self.centres[index], self.rotations[index], self.radii[index]).signed

    def clearance_batch(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """points [K, 3] -> (clearance [K] in metres, index [K] of the closest splat)."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        k = pts.shape[0]
        _, nn = self._tree.query(pts, k=self.n_upper)
        nn = np.asarray(nn).reshape(k, self.n_upper)
        rows = np.repeat(np.arange(k), self.n_upper)
        sd = self.signed_distances(pts[rows], nn.ravel()).reshape(k, self.n_upper)
        j = np.argmin(sd, axis=1)
        best = sd[np.arange(k), j]
        best_i = nn[np.arange(k), j]
        pr, pi = [], []
        for idx, tree, rb in self._bins:
            lists = tree.query_ball_point(pts, np.maximum(best + rb, 0.0), return_sorted=False)
            lens = np.fromiter((len(l) for l in lists), dtype=np.int64, count=k)
            if lens.sum() == 0:
                continue
            pr.append(np.repeat(np.arange(k), lens))
            pi.append(idx[np.concatenate([np.asarray(l, dtype=np.int64) for l in lists])])
        if pr:
            rows = np.concatenate(pr)
            cand = np.concatenate(pi)
            sdc = self.signed_distances(pts[rows], cand)
            order = np.lexsort((sdc, rows))
            rows_s, sdc_s, cand_s = rows[order], sdc[order], cand[order]
            first = np.ones(rows_s.size, dtype=bool)
            first[1:] = rows_s[1:] != rows_s[:-1]
            r0, v0, c0 = rows_s[first], sdc_s[first], cand_s[first]
            better = v0 < best[r0]
            best[r0[better]] = v0[better]
            best_i[r0[better]] = c0[better]
        return best - self.r_robot, best_i

    def clearance(self, p: np.ndarray) -> tuple[float, int]:
        """(min distance from the robot ball's surface to any splat ellipsoid [m], splat index)."""
        c, i = self.clearance_batch(np.asarray(p, dtype=np.float64).reshape(1, 3))
        return float(c[0]), int(i[0])

    def in_contact(self, p: np.ndarray) -> bool:
        return self.clearance(p)[0] < 0.0

    def brute_force_clearance(self, p: np.ndarray) -> tuple[float, int]:
        """Reference: every splat evaluated."""
        sd = self.signed_distances(np.asarray(p, dtype=np.float64), np.arange(self.n))
        i = int(np.argmin(sd))
        return float(sd[i] - self.r_robot), i
