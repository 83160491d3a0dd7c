"""AV@R collision risk of one robot position against every splat (paper Sec. III-B).

The distance from the robot at p to splat i, linearised along u = (mu_i - p)/|mu_i - p|,
is d_i ~ N(m_i, s_i^2) with m_i = |mu_i - p| and s_i^2 = u^T Sigma_i u + sigma_i^2
(sigma_i^2: the belief's extra position variance, 0 if none). The AV@R at confidence
eps is the mean of the worst (1 - eps) tail of d_i (docs/references.md §1: higher eps is more
conservative):

    AV@R_eps(d_i) = m_i - c_eps s_i,     c_eps = phi(Phi^-1(1 - eps)) / (1 - eps)

and the risk margin of the inflated robot is rho_i(p) = m_i - c_eps s_i - r_v.

This module is the plain float64 reference (all N splats, vectorised numpy), with the
closed-form gradient and Hessian in p. Writing w = mu - p, b = |w|^2, q = w^T Sigma w / b:

    grad_w q  = 2 (Sigma w - q w) / b
    hess_w q  = 2 (Sigma - q I)/b - 2 (w grad_q^T + grad_q w^T)/b
    grad_p rho = -(u - c grad_w s),     hess_p rho = (I - u u^T)/m - c hess_w s

(grad_p = -grad_w, hess_p = hess_w, s = sqrt(q + sigma^2)).

At a splat's centre (b = |w|^2 < CENTRE_B2, p within 1e-12 m of mu_i, where u is undefined
and 1/m, 1/b blow up) the convention is

    rho_i := -c_eps sqrt(max_j Sigma_i,jj + sigma_i^2) - r_v,

the formula's infimum over the three axis directions u = e_j (u^T Sigma_i u = Sigma_i,jj) at m_i = 0:
deep inside the splat (h_s < -r_v there: the rows brake or recover). Why not the infimum over every
direction (lambda_max) or the trace: the fast kernels' gather and tail bound rely on
rho_i >= |mu_i - p| - kappa_k, kappa_k = c_eps s_max,k + r_v with s_max,k^2 >= lambda_max +
sigma^2 over class k (shared.safety.barrier), and max_j Sigma_jj <= lambda_max keeps that, where the
trace (up to 3 lambda_max) did not: the first form took it, and a review found the fast h 1.6 mm
above the brute force at a centre beside a larger splat, its bound 5e-11
(tests/safety/test_barrier_centre.py). lambda_max itself would keep it too, but its evaluation in the
gather's innermost loop cost evaluate 11-15% (a Jacobi solve inlined there, even never taken:
measured alone); the diagonal costs nothing. rho_i is not differentiable
there: its gradient and Hessian come back 0 and the callers leave such a term out of the
derivative sums, its weight counted as left out (the derivatives' error bound is then inf:
shared.safety.barrier). The same b, in the same float order, decides it in every evaluator
(the brute force here, the fast kernels' shared.safety.barrier_rows._rho_row).
"""

from __future__ import annotations

import math
from statistics import NormalDist
from typing import Literal, cast, overload

import numpy as np

from shared.maps.splatmap import quat_to_rotmat

_STD_NORMAL = NormalDist()
CENTRE_B2 = 1e-24  # [m^2] |mu_i - p|^2 below this: p is at splat i's centre (see the module docstring)


def avar_coeff(eps: float) -> float:
    """c_eps with AV@R_eps(N(m, s^2)) = m - c_eps * s, the lower (1 - eps) tail mean."""
    if not 0.0 < eps < 1.0:
        raise ValueError(f"eps: expected a confidence level in (0, 1), got {eps}")
    z = _STD_NORMAL.inv_cdf(1.0 - eps)
    return math.exp(-0.5 * z * z) / math.sqrt(2.0 * math.pi) / (1.0 - eps)


def covariance_upper(covs: np.ndarray) -> np.ndarray:
    """[N, 3, 3] symmetric -> [N, 6] (xx, xy, xz, yy, yz, zz), float64."""
    c = np.asarray(covs, dtype=np.float64)
    return np.stack([c[:, 0, 0], c[:, 0, 1], c[:, 0, 2], c[:, 1, 1], c[:, 1, 2], c[:, 2, 2]], axis=1)


def map_covariance_upper(quats: np.ndarray, log_scales: np.ndarray, chunk: int = 1 << 17) -> np.ndarray:
    """The upper triangles [N, 6] of Sigma = R S S^T R^T from raw quaternions [N, 4] and
    log-scales [N, 3], float64, computed in chunks: the same numbers as
    covariance_upper(SplatMap.covariances) without the [N, 3, 3] float64 rotations and
    covariances (144 bytes a splat) that SplatMap caches on itself."""
    n = len(quats)
    out = np.empty((n, 6))
    iu = ([0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2])
    for a in range(0, n, chunk):
        q = np.asarray(quats[a:a + chunk], dtype=np.float64)
        q = q / np.linalg.norm(q, axis=1, keepdims=True)
        rs = quat_to_rotmat(q) * np.exp(np.asarray(log_scales[a:a + chunk], dtype=np.float64))[:, None, :]
        c = rs @ np.swapaxes(rs, 1, 2)
        out[a:a + chunk] = c[:, iu[0], iu[1]]
    return out


def centre_variance(covs: np.ndarray) -> np.ndarray:  # [K, 3, 3] -> [K]
    """The largest diagonal entry of each covariance: u^T Sigma u over the axis directions at most
    (the convention at a centre, module docstring)."""
    out: np.ndarray = np.asarray(covs, dtype=np.float64).diagonal(axis1=1, axis2=2).max(axis=1)
    return out


@overload
def splat_risk(p: np.ndarray, means: np.ndarray, covs: np.ndarray, pos_var: np.ndarray | None,
               eps: float, r_v: float, derivatives: Literal[False]) -> np.ndarray: ...
@overload
def splat_risk(p: np.ndarray, means: np.ndarray, covs: np.ndarray, pos_var: np.ndarray | None,
               eps: float, r_v: float,
               derivatives: Literal[True] = ...) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...
def splat_risk(p: np.ndarray,  # [3]
               means: np.ndarray,  # [N, 3]
               covs: np.ndarray,  # [N, 3, 3]
               pos_var: np.ndarray | None,  # [N] or None
               eps: float, r_v: float,
               derivatives: bool = True) -> np.ndarray | tuple[np.ndarray, np.ndarray, np.ndarray]:
    """rho_i(p) for every splat, and (if asked) grad [N, 3] and Hessian [N, 3, 3] in p.

    p: [3]; means: [N, 3]; covs: [N, 3, 3]; pos_var: [N] or None.
    """
    c = avar_coeff(eps)
    w = np.asarray(means, dtype=np.float64) - np.asarray(p, dtype=np.float64)  # [N, 3]
    b = np.einsum("ni,ni->n", w, w)
    ctr = b < CENTRE_B2  # at a centre: the convention below, after the formula run on a safe b and w
    any_ctr = bool(ctr.any())
    if any_ctr:
        w = np.where(ctr[:, None], 1.0, w)
        b = np.where(ctr, 3.0, b)
    m = np.sqrt(b)
    Sw = np.einsum("nij,nj->ni", covs, w)
    q = np.einsum("ni,ni->n", w, Sw) / b
    s2 = q + (0.0 if pos_var is None else np.asarray(pos_var, dtype=np.float64))
    s = np.sqrt(s2)
    rho: np.ndarray = m - c * s - r_v  # [N]
    if any_ctr:
        dmax = centre_variance(np.asarray(covs, dtype=np.float64)[ctr])
        v = 0.0 if pos_var is None else np.asarray(pos_var, dtype=np.float64)[ctr]
        rho[ctr] = -c * np.sqrt(dmax + v) - r_v
    if not derivatives:
        return rho
    u = w / m[:, None]
    grad_q = 2.0 * (Sw - q[:, None] * w) / b[:, None]
    grad_s = grad_q / (2.0 * s[:, None])
    eye = np.eye(3)
    hess_q = (2.0 * (covs - q[:, None, None] * eye) / b[:, None, None]
              - 2.0 * (w[:, :, None] * grad_q[:, None, :] + grad_q[:, :, None] * w[:, None, :]) / b[:, None, None])
    hess_s = (hess_q / (2.0 * s[:, None, None])
              - grad_q[:, :, None] * grad_q[:, None, :] / (4.0 * s2[:, None, None] * s[:, None, None]))
    grad = -(u - c * grad_s)
    hess = (eye - u[:, :, None] * u[:, None, :]) / m[:, None, None] - c * hess_s
    if any_ctr:  # not differentiable there: 0, left out by the callers (BruteForceBarrier.evaluate)
        grad[ctr] = 0.0
        hess[ctr] = 0.0
    return rho, grad, hess


def at_centre(p: np.ndarray, means: np.ndarray) -> np.ndarray:  # p [3], means [N, 3] -> [N] bool
    """Whether p sits at splat i's centre (|mu_i - p|^2 < CENTRE_B2, the b of splat_risk)."""
    w = np.asarray(means, dtype=np.float64) - np.asarray(p, dtype=np.float64)
    ctr: np.ndarray = np.einsum("ni,ni->n", w, w) < CENTRE_B2
    return ctr


@overload
def log_sum_exp_min(rho: np.ndarray, grad: None, hess: None, beta: float) -> tuple[float, None, None]: ...
@overload
def log_sum_exp_min(rho: np.ndarray, grad: np.ndarray, hess: np.ndarray,
                    beta: float) -> tuple[float, np.ndarray, np.ndarray]: ...
def log_sum_exp_min(rho: np.ndarray,  # [N]
                    grad: np.ndarray | None,  # [N, 3] or None
                    hess: np.ndarray | None,  # [N, 3, 3] (with grad) or None
                    beta: float) -> tuple[float, np.ndarray | None, np.ndarray | None]:
    """h = -(1/beta) log sum exp(-beta rho_i), shifted by min rho so any beta is stable.

    grad h = sum_i w_i grad rho_i,  hess h = sum_i w_i hess rho_i - beta (sum_i w_i g_i g_i^T - g g^T),
    with w = softmax(-beta rho).
    """
    rho_min = float(rho.min())
    e = np.exp(-beta * (rho - rho_min))
    S = float(e.sum())
    h = rho_min - math.log(S) / beta
    if grad is None:
        return h, None, None
    wts = e / S
    g = wts @ grad
    H = (np.einsum("n,nij->ij", wts, cast(np.ndarray, hess))
         - beta * (np.einsum("n,ni,nj->ij", wts, grad, grad) - np.outer(g, g)))
    return h, g, H
