"""A tighter AV@R risk for anisotropic splats, and the opacity-aware risk form (issue 31
items 5 and 6; docs/design/maths.md, "Tight risk" and "Opacity-aware risk").

Tight risk. For X ~ N(mu, A) (A = Sigma + sigma^2 I, sigma^2 the belief's pos_var) and any
unit v, |X - p| >= <X - p, v>, which is N(<mu - p, v>, v^T A v); AV@R (the lower-tail mean)
is monotone, so AV@R_eps(|X - p|) >= <mu - p, v> - c_eps sqrt(v^T A v) for every v. Today's
risk (shared.safety.risk) takes v = u = (mu - p)/|mu - p|. The best v gives

    sup_|v|=1 [ <mu - p, v> - c_eps |A^(1/2) v| ] = sd(p, E_c),   E_c = {x : (x-mu)^T A^-1 (x-mu) <= c_eps^2}

(c_eps |A^(1/2) v| is E_c's support function; the sup over v of the separation is the
distance for p outside, minus the depth inside). So

    rho_t,i(p) = sd(p, E_c,i) - r_v  >=  rho_i(p)   (equal for isotropic splats)

is still a certified lower bound of AV@R_eps(|X - p|) - r_v, and the tightest one of that family.

Opacity-aware form: splat i is a surface only where alpha_i exp(-d^2/2) >= tau, i.e. the
ellipsoid E_k,i with k_i = sqrt(2 ln(alpha_i / tau)) (empty when alpha_i <= tau); its risk is
sd(p, E_k,i) - r_v (exact) or the linearised |mu - p| - k_i sqrt(u^T A u) - r_v (a lower bound).

Everything is float64 numpy over all N splats (the reference). The signed distance solves
the closest point on the ellipsoid in its eigenframe: x_j = e_j^2 y_j / (e_j^2 + t) with t the
root of F(t) = sum_j e_j^2 y_j^2 / (e_j^2 + t)^2 = 1 (t > 0 outside, in (-e_min^2, 0) inside);
the gradient is the outward unit normal at x and the Hessian follows by implicit
differentiation of F(t, y) = 1.

At a splat's centre (|y|^2 < shared.safety.risk.CENTRE_B2, where the root's e_min^2 + t is 0)
sd := -e_min - |y| (exact at y = 0; sd is 1-Lipschitz, so a lower value within 1e-12 m), with 0
derivatives (not differentiable there); the linearised opacity form takes shared.safety.risk's
convention, -k_i sqrt(max_j A_i,jj) - r_v.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal, overload

import numpy as np

from shared.maps.splatmap import SplatMap
from shared.safety.risk import CENTRE_B2, avar_coeff, centre_variance

_NEWTON_ITERS = 100
_BISECT_ITERS = 80


def opacity_scale(opacities: np.ndarray, tau: float) -> np.ndarray:
    """k_i = sqrt(2 ln(alpha_i / tau)) [N]: the Mahalanobis radius where alpha_i exp(-d^2/2) = tau;
    NaN where alpha_i <= tau (the splat is no surface at level tau)."""
    if not 0.0 < tau < 1.0:
        raise ValueError(f"tau: expected a density level in (0, 1), got {tau}")
    a = np.asarray(opacities, dtype=np.float64)
    ratio = np.where(a > tau, a / tau, 1.0)
    k = np.sqrt(2.0 * np.log(ratio))
    return np.where(a > tau, k, np.nan)


def level_set_map(splat_map: SplatMap, tau: float, eps: float | None = None) -> SplatMap:
    """The map of the opacity-aware form at level tau: the splats with alpha_i > tau, each with
    its scales times k_i, so that its 1-sigma ellipsoid is E_k,i (the form's obstacle: the
    ground truth of its meaning, e.g. for shared.safety.contact.GroundTruthContact).

    With `eps`, the scales are times k_i / c_eps instead: today's linearised risk on that map,
    |mu - p| - c_eps sqrt(u^T Sigma' u + sigma^2) - r_v, is then the linearised opacity-aware
    risk |mu - p| - sqrt(k_i^2 u^T Sigma u + c_eps^2 sigma^2) - r_v (the belief's pos_var sigma^2
    keeps its AV@R coefficient), so the certified fast barrier, the planner and the filter run
    it unchanged. That map is built for one eps: a later eps change scales every level
    ellipsoid by c_new / c_old (build it again)."""
    k = opacity_scale(splat_map.opacities, tau)
    keep = np.isfinite(k) & (k > 0.0)
    sub = splat_map.subset(keep)
    factor = k[keep] if eps is None else k[keep] / avar_coeff(eps)
    log_scales = np.asarray(sub.log_scales, dtype=np.float64) + np.log(factor)[:, None]
    return dataclasses.replace(sub, log_scales=log_scales.astype(np.float32))


def _solve_t(y: np.ndarray, e2: np.ndarray, outside: np.ndarray) -> np.ndarray:
    """The root t [N] of F(t) = sum e2 y^2 / (e2 + t)^2 = 1 on the branch t > -min e2."""
    ay = np.abs(y) * np.sqrt(e2)
    lower = np.max(ay - e2, axis=1)  # each term alone <= 1 at the root: t >= e_j |y_j| - e_j^2
    e2min = e2.min(axis=1)
    # inside: bisection on [max(lower, -e2min), 0] (F decreasing there, F(0) < 1)
    lo = np.maximum(lower, -e2min)
    hi = np.zeros_like(lo)
    ins = ~outside
    if ins.any():
        a, b = lo[ins], hi[ins]
        yi, ei = y[ins], e2[ins]
        for _ in range(_BISECT_ITERS):
            mid = 0.5 * (a + b)
            f = np.sum(ei * yi * yi / (ei + mid[:, None]) ** 2, axis=1)
            big = f > 1.0
            a = np.where(big, mid, a)
            b = np.where(big, b, mid)
        lo[ins] = 0.5 * (a + b)
    # outside: Newton from a point left of the root; F is convex and decreasing, so the
    # iterates rise monotonically to the root
    t: np.ndarray = np.where(outside, np.maximum(lower, 0.0), lo)
    for _ in range(_NEWTON_ITERS):
        den = e2 + t[:, None]
        num = e2 * y * y
        f = np.sum(num / den ** 2, axis=1) - 1.0
        df = -2.0 * np.sum(num / den ** 3, axis=1)
        step = np.where(df < 0.0, f / np.where(df < 0.0, df, -1.0), 0.0)
        t_new = t - step
        t_new = np.where(outside, np.maximum(t_new, t), np.clip(t_new, -e2min, 0.0))
        done = np.all(np.abs(t_new - t) <= 1e-15 * (np.abs(t) + e2.max(axis=1)))
        t = t_new
        if done:
            break
    return t


@overload
def ellipsoid_signed_distance(p: np.ndarray, means: np.ndarray, cov: np.ndarray | None, k: np.ndarray | float,
                              derivatives: Literal[False],
                              frames: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray: ...
@overload
def ellipsoid_signed_distance(p: np.ndarray, means: np.ndarray, cov: np.ndarray | None, k: np.ndarray | float,
                              derivatives: Literal[True] = ...,
                              frames: tuple[np.ndarray, np.ndarray] | None = None
                              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...
def ellipsoid_signed_distance(p: np.ndarray,  # [3]
                              means: np.ndarray,  # [N, 3]
                              cov: np.ndarray | None,  # [N, 3, 3]
                              k: np.ndarray | float,  # [N] or scalar, > 0
                              derivatives: bool = True,
                              frames: tuple[np.ndarray, np.ndarray] | None = None,
                              ) -> np.ndarray | tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Signed distance [N] from p to E_k = {x : (x - mu)^T cov^-1 (x - mu) <= k^2} (positive
    outside), and (if asked) its gradient [N, 3] and Hessian [N, 3, 3] in p. `frames`:
    np.linalg.eigh(cov) computed once (many points against one map); then cov is not read."""
    if frames is None:
        if cov is None:
            raise ValueError("ellipsoid_signed_distance: give cov or its frames")
        frames = np.linalg.eigh(np.asarray(cov, dtype=np.float64))  # cov = R diag(lam) R^T
    lam, R = frames
    kk = np.broadcast_to(np.asarray(k, dtype=np.float64), (len(lam),))
    e2 = kk[:, None] ** 2 * np.maximum(lam, 0.0)  # squared semi-axes
    y = np.einsum("nji,nj->ni", R, np.asarray(p, dtype=np.float64) - np.asarray(means, dtype=np.float64))
    yy = np.einsum("ni,ni->n", y, y)
    ctr = yy < CENTRE_B2
    if ctr.any():  # at a centre (module docstring); the other rows as without it
        off = ~ctr
        sd_c = np.empty(len(lam))
        sd_c[ctr] = -np.sqrt(e2[ctr].min(axis=1)) - np.sqrt(yy[ctr])
        g_c, H_c = np.zeros((len(lam), 3)), np.zeros((len(lam), 3, 3))
        if off.any() and derivatives:
            sd_c[off], g_c[off], H_c[off] = ellipsoid_signed_distance(p, np.asarray(means)[off], None, kk[off], True,
                                                                      (lam[off], R[off]))
        elif off.any():
            sd_c[off] = ellipsoid_signed_distance(p, np.asarray(means)[off], None, kk[off], False, (lam[off], R[off]))
        return (sd_c, g_c, H_c) if derivatives else sd_c
    outside = np.sum(y * y / e2, axis=1) > 1.0
    t = _solve_t(y, e2, outside)
    den = e2 + t[:, None]
    r = y * t[:, None] / den  # y - x, x the closest point
    dist = np.sqrt(np.sum(r * r, axis=1))
    sd: np.ndarray = np.where(outside, dist, -dist)
    if not derivatives:
        return sd
    g_y = r / sd[:, None]  # the outward unit normal at x
    dF_dy = 2.0 * e2 * y / den ** 2
    dF_dt = -2.0 * np.sum(e2 * y * y / den ** 3, axis=1)
    dt_dy = -dF_dy / dF_dt[:, None]
    dr_dy = (np.einsum("nj,jk->njk", t[:, None] / den, np.eye(3))
             + (e2 * y / den ** 2)[:, :, None] * dt_dy[:, None, :])
    proj = np.eye(3) - g_y[:, :, None] * g_y[:, None, :]
    H_y = proj @ dr_dy / sd[:, None, None]
    H_y = 0.5 * (H_y + np.swapaxes(H_y, 1, 2))
    grad = np.einsum("nij,nj->ni", R, g_y)
    hess = R @ H_y @ np.swapaxes(R, 1, 2)
    return sd, grad, hess


def _inflated(covs: np.ndarray, pos_var: np.ndarray | None) -> np.ndarray:
    c = np.asarray(covs, dtype=np.float64)
    if pos_var is None:
        return c
    return c + np.asarray(pos_var, dtype=np.float64)[:, None, None] * np.eye(3)


@overload
def tight_splat_risk(p: np.ndarray, means: np.ndarray, covs: np.ndarray, pos_var: np.ndarray | None,
                     eps: float, r_v: float, derivatives: Literal[False]) -> np.ndarray: ...
@overload
def tight_splat_risk(p: np.ndarray, means: np.ndarray, covs: np.ndarray, pos_var: np.ndarray | None,
                     eps: float, r_v: float,
                     derivatives: Literal[True] = ...) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...
def tight_splat_risk(p: np.ndarray, means: np.ndarray, covs: np.ndarray, pos_var: np.ndarray | None,
                     eps: float, r_v: float,
                     derivatives: bool = True) -> np.ndarray | tuple[np.ndarray, np.ndarray, np.ndarray]:
    """rho_t,i(p) = sd(p, E_c_eps(Sigma_i + sigma_i^2 I)) - r_v [N] (>= shared.safety.risk's rho_i,
    <= AV@R_eps(|X_i - p|) - r_v), and (if asked) grad [N, 3] and Hessian [N, 3, 3] in p."""
    c = avar_coeff(eps)
    A = _inflated(covs, pos_var)
    if not derivatives:
        rho: np.ndarray = ellipsoid_signed_distance(p, means, A, c, derivatives=False) - r_v
        return rho
    sd, g, H = ellipsoid_signed_distance(p, means, A, c)
    return sd - r_v, g, H


def opacity_splat_risk(p: np.ndarray, means: np.ndarray, covs: np.ndarray, opacities: np.ndarray,
                       tau: float, r_v: float, linearised: bool = False) -> np.ndarray:
    """The opacity-aware risk [N] at level tau: sd(p, E_k,i) - r_v with k_i = sqrt(2 ln(alpha_i/tau))
    (the exact distance: the ground truth of this form), or with `linearised` the lower bound
    |mu_i - p| - k_i sqrt(u^T Sigma_i u) - r_v. +inf for a splat with alpha_i <= tau."""
    k = opacity_scale(opacities, tau)
    keep = np.isfinite(k) & (k > 0.0)
    out = np.full(len(k), math.inf)
    if not keep.any():
        return out
    mu = np.asarray(means, dtype=np.float64)[keep]
    cv = np.asarray(covs, dtype=np.float64)[keep]
    if linearised:
        w = mu - np.asarray(p, dtype=np.float64)
        b = np.einsum("ni,ni->n", w, w)
        ctr = b < CENTRE_B2  # at a centre: shared.safety.risk's convention
        q = np.einsum("ni,nij,nj->n", w, cv, w) / np.where(ctr, 1.0, b)
        lin = np.sqrt(b) - k[keep] * np.sqrt(q) - r_v
        if ctr.any():
            lin[ctr] = -k[keep][ctr] * np.sqrt(centre_variance(cv[ctr])) - r_v
        out[keep] = lin
    else:
        out[keep] = ellipsoid_signed_distance(p, mu, cv, k[keep], derivatives=False) - r_v
    return out
