"""The SAFER-Splat baseline (chengine/safer-splat), re-implemented without its bugs.

Per control step, for ALL N splats (vectorised numpy over N, no spatial index, as the
original's torch code), with y_i the closest point on the 1-sigma ellipsoid i
(Eberly's bisection, 25 halvings as the original) and s_i = +1 outside, -1 inside:

    h_i(p)      = s_i |p - y_i|^2 - r^2
    grad h_i    = 2 s_i (p - y_i)
    hess h_i    = 2 s_i Q (I - J) Q^T                       (WORLD frame)

where Q is the splat's sorted/reflected frame (shared.safety.ellipsoid.sorted_frames) and
J = dx/dy is the Jacobian of the closest-point map in that frame,
    J = diag(r / (s + r)) - w w^T / D,  w_j = r_j y_j / (s + r_j)^2,  D = sum_j r_j y_j^2 / (s + r_j)^3,
(x_j = r_j y_j / (s + r_j), r_j = (e_j / e_2)^2, s Eberly's root). The original returns
this Hessian in the splat's local frame, never rotated back; here it is rotated.

Double integrator x = [p, v], u = acceleration. Second-order exponential CBF, one row
per splat (a = 5, b = 1), normalised by |grad h_i|:

    grad h_i^T u >= -v^T hess h_i v - (a + b) grad h_i^T v - a b h_i

Pruning (as the original): the rows with h_i > 0 all contain the point
u0 = -(a + b) v strictly inside (v^T hess h_i v >= 0 outside a convex set), so their
irredundant subset is the set of vertices of conv({0} u {a_i / (b_i - a_i^T u0)}) in the
dual (A u <= b form), found with qhull; rows with h_i <= 0 are kept as they are.

QP (proxsuite dense, built every step as the original builds Clarabel every step):

    minimize_u  1/2 |u|^2 - u_des^T u    subject to the kept rows;  no input bounds.

On a solver failure or an infeasible row set the original returns u_des unfiltered;
here the answer is maximal braking, -a_brake v / |v|, and the status says which.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import cast

import numpy as np
import proxsuite
from scipy.optimize import linprog
from scipy.spatial import ConvexHull

from shared.maps.splatmap import SplatMap
from shared.safety.ellipsoid import DEFAULT_K_SIGMA, eberly_sorted, sorted_frames, splat_radii
from shared.safety.filter import FilterResult
from shared.safety.interfaces import Status

log = logging.getLogger(__name__)

N_ITER_SAFERSPLAT = 25  # bisection halvings in the original
FEAS_TOL = 1e-7  # tolerated row violation of a solved QP (rows are unit-normalised)
_INF = 1e20


@dataclass(frozen=True)
class SplatBarriers:
    h: np.ndarray  # [N] s |p - y|^2 - r^2  [m^2]
    grad: np.ndarray  # [N, 3] world frame
    hess: np.ndarray  # [N, 3, 3] world frame
    closest: np.ndarray  # [N, 3] closest ellipsoid surface points (world)
    inside: np.ndarray  # [N] bool, p inside the ellipsoid


def splat_barriers(p: np.ndarray,  # [3]
                   centres: np.ndarray,  # [N, 3]
                   rotations: np.ndarray,  # [N, 3, 3]
                   radii: np.ndarray,  # [N, 3] semi-axes
                   r_robot: float, n_iter: int | None = N_ITER_SAFERSPLAT) -> SplatBarriers:
    """h_i, grad h_i, hess h_i (world frame) for every ellipsoid.

    p: [3]; centres: [N, 3]; rotations: [N, 3, 3]; radii: [N, 3] semi-axes.
    """
    fr = sorted_frames(p, centres, rotations, radii)
    y, e, Q = fr.y, fr.e, fr.Q
    x, s, inside, dist = eberly_sorted(y, e, n_iter)
    sign = np.where(inside, -1.0, 1.0)
    h = sign * dist * dist - r_robot * r_robot
    diff = y - x  # sorted frame
    grad = 2.0 * sign[:, None] * np.einsum("nij,nj->ni", Q, diff)
    # closest-point Jacobian in the sorted frame; for the closed-form branches (s NaN)
    # recover t from the normal: y - x = t * x / e^2 (componentwise where x != 0)
    r = (e / e[:, 2:3]) ** 2
    s_use = s.copy()
    bad = ~np.isfinite(s_use)
    if bad.any():
        xb, yb, eb = x[bad], y[bad], e[bad]
        k = np.argmax(np.abs(xb) / eb, axis=1)
        rows = np.arange(xb.shape[0])
        t = (yb[rows, k] - xb[rows, k]) * eb[rows, k] ** 2 / xb[rows, k]
        s_use[bad] = t / eb[:, 2] ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        den = s_use[:, None] + r
        a = r / den
        w = r * y / den ** 2
        D = np.einsum("nj,nj->n", r * y * y, 1.0 / den ** 3)
        # world: Q J Q^T = Q diag(a) Q^T - (Q w)(Q w)^T / D
        Qw = np.einsum("nij,nj->ni", Q, w)
        QJQ = (Q * a[:, None, :]) @ np.swapaxes(Q, 1, 2) - Qw[:, :, None] * (Qw / D[:, None])[:, None, :]
        hess = 2.0 * sign[:, None, None] * (np.eye(3) - QJQ)
    hess = np.where(np.isfinite(hess), hess, 0.0)  # medial-axis points (measure zero)
    closest = np.asarray(centres, dtype=np.float64) + np.einsum("nij,nj->ni", Q, x)
    return SplatBarriers(h=h, grad=grad, hess=hess, closest=closest, inside=inside)


def cbf_rows(sb: SplatBarriers, v: np.ndarray,  # v [3]
             a: float, b: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit-normalised rows A u >= l of the second-order exponential CBF.

    Returns (A [N, 3], l [N], norms [N]); a row whose gradient vanishes is left
    unnormalised (0 >= l).
    """
    v = np.asarray(v, dtype=np.float64)
    vHv = np.einsum("i,nij,j->n", v, sb.hess, v)
    gv = sb.grad @ v
    rhs = -vHv - (a + b) * gv - a * b * sb.h
    norms = np.linalg.norm(sb.grad, axis=1)
    scale = np.where(norms > 1e-300, norms, 1.0)
    return sb.grad / scale[:, None], rhs / scale, norms


def prune_rows(A: np.ndarray, l: np.ndarray, u0: np.ndarray) -> np.ndarray:  # A [N, 3], l [N], u0 [3] -> [K]
    """Indices of an irredundant subset of {u : A u >= l}, given u0 with A u0 > l.

    Dual: with c_i = A_i u0 - l_i > 0, row i is redundant iff -A_i / c_i is not a vertex of
    conv({0} u {-A_j / c_j}). Falls back to all rows when qhull cannot run (too few or
    degenerate points); rows with c_i <= 0 (not strictly satisfied at u0) are always kept.
    """
    n = A.shape[0]
    c = A @ u0 - l
    strict = c > 1e-12 * np.maximum(1.0, np.abs(l))
    keep_always = np.flatnonzero(~strict)
    cand = np.flatnonzero(strict)
    if cand.size < 4:
        return np.arange(n)
    dual = -A[cand] / c[cand, None]
    pts = np.vstack([np.zeros((1, 3)), dual])
    try:
        hull = ConvexHull(pts)
    except Exception:  # qhull: degenerate (coplanar / too few) input
        return np.arange(n)
    verts = hull.vertices
    verts = verts[verts > 0] - 1
    return np.sort(np.concatenate([cand[verts], keep_always]))


class SaferSplatFilter:
    """SAFER-Splat's filter for the double integrator; `.step(x, u_des) -> FilterResult`."""

    def __init__(self, splat_map: SplatMap, r_robot: float, a: float = 5.0, b: float = 1.0,
                 k_sigma: float = DEFAULT_K_SIGMA, n_iter: int | None = N_ITER_SAFERSPLAT,
                 prune: bool = True, brake_accel: float = 2.0, max_iter: int = 1000,
                 eps_abs: float = 1e-9) -> None:
        if len(splat_map) == 0:
            raise ValueError("splat_map: the map has no splats")
        for name, val in (("r_robot", r_robot), ("a", a), ("b", b), ("brake_accel", brake_accel)):
            if not (np.isfinite(val) and val >= 0):
                raise ValueError(f"{name}: expected a non-negative number, got {val}")
        self.r_robot, self.a, self.b = float(r_robot), float(a), float(b)
        self.n_iter, self.prune = n_iter, prune
        self.brake_accel = float(brake_accel)
        self.max_iter, self.eps_abs = int(max_iter), float(eps_abs)
        self.centres = splat_map.means.astype(np.float64)
        self.rotations = splat_map.rotations
        self.radii = splat_radii(splat_map.scales, k_sigma)
        self.n_splats = len(splat_map)

    def barriers(self, p: np.ndarray, n_iter: int | None | str = "default") -> SplatBarriers:
        it = self.n_iter if n_iter == "default" else cast("int | None", n_iter)
        return splat_barriers(p, self.centres, self.rotations, self.radii, self.r_robot, it)

    def rows(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, SplatBarriers]:
        """All rows (A [N, 3], l [N]) at state x [6], and the barriers."""
        sb = self.barriers(x[0:3])
        A, l, _ = cbf_rows(sb, x[3:6], self.a, self.b)
        return A, l, sb

    def brake(self, x: np.ndarray) -> np.ndarray:
        v = np.asarray(x[3:6], dtype=np.float64)
        speed = float(np.linalg.norm(v))
        return np.zeros(3) if speed < 1e-9 else -self.brake_accel * v / speed

    def solve_qp(self, A: np.ndarray, l: np.ndarray,  # [K, 3], [K]
                 u_des: np.ndarray) -> tuple[np.ndarray | None, Status, int]:  # [3]
        """min 1/2|u|^2 - u_des^T u s.t. A u >= l. Returns (u or None, status, iterations)."""
        k = A.shape[0]
        if k == 0:
            return u_des.copy(), "ok", 0
        qp = proxsuite.proxqp.dense.QP(3, 0, k)
        st = qp.settings
        st.eps_abs, st.eps_rel, st.max_iter, st.verbose = self.eps_abs, 0.0, self.max_iter, False
        qp.init(np.eye(3), -u_des, None, None, A, l, np.full(k, _INF))
        qp.solve()
        res = qp.results
        u = np.array(res.x)
        ok = (res.info.status == proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED and np.isfinite(u).all()
              and float((l - A @ u).max()) <= FEAS_TOL * max(1.0, float(np.abs(l).max())))
        if ok:
            return u, "ok", int(res.info.iter)
        # proxsuite does not report infeasibility: decide it with an LP
        lp = linprog(np.zeros(3), A_ub=-A, b_ub=-l, bounds=[(None, None)] * 3, method="highs")
        status: Status = "safety_infeasible" if lp.status == 2 else "solver_failed"
        return None, status, int(res.info.iter)

    def reset(self) -> None:
        """Nothing to forget: the QP is built anew every step."""

    def step(self, x: np.ndarray, u_ref: np.ndarray, dt: float | None = None) -> FilterResult:
        """dt, the tick the input is held, is not used (SAFER-Splat's CBF is continuous-time): it is
        taken so that both filters are stepped alike."""
        t0 = time.perf_counter()
        x = np.asarray(x, dtype=np.float64)
        u_des = np.asarray(u_ref, dtype=np.float64)
        A, l, sb = self.rows(x)
        t1 = time.perf_counter()
        n_all = A.shape[0]
        if self.prune:
            free = sb.h > 0.0
            idx_free = np.flatnonzero(free)
            u0 = -(self.a + self.b) * x[3:6]
            kept_free = idx_free[prune_rows(A[idx_free], l[idx_free], u0)]
            keep = np.concatenate([kept_free, np.flatnonzero(~free)])
        else:
            keep = np.arange(n_all)
        Ak, lk = A[keep], l[keep]
        t2 = time.perf_counter()
        u, status, iters = self.solve_qp(Ak, lk, u_des)
        if u is None:
            u = self.brake(x)
            log.debug("SAFER-Splat QP %s: braking", status)
        t3 = time.perf_counter()
        h_min = float(sb.h.min())
        info = {
            "n_rows": n_all, "n_kept": int(keep.size), "n_collision": int((sb.h <= 0).sum()),
            "kept": keep, "A": Ak, "l": lk, "iterations": iters, "u_des": u_des,
            "barrier_ms": (t1 - t0) * 1e3, "prune_ms": (t2 - t1) * 1e3, "qp_ms": (t3 - t2) * 1e3,
            "closest_splat": int(np.argmin(sb.h)),
        }
        return FilterResult(u=u, status=status, h=h_min, step_ms=(t3 - t0) * 1e3, info=info)
