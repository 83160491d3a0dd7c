"""lipschitz_kernels._front_rows (one numba pass) against the numpy expressions it replaced:
the same sqrt A and sqrt B, bitwise, on a trained-like map, round splats and degenerate rows, and
the same front (each level's largest A and smallest B: ndimage's labelled max / min then)."""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

from shared.maps.scenes import make_scene
from shared.safety.lipschitz import LEVELS, SQRT_B_HI, SQRT_B_LO, _lambda_max, gradient_front
from shared.safety.lipschitz_kernels import _front_rows
from shared.safety.spatial_index import SpatialIndex


def reference_rows(cov6: np.ndarray, var: np.ndarray, lam_max: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The numpy per-splat pass of gradient_front as it was."""
    xx, xy, xz, yy, yz, zz = (cov6[:, k] for k in range(6))
    tr = xx + yy + zz
    det = xx * (yy * zz - yz * yz) - xy * (xy * zz - yz * xz) + xz * (xy * yz - yy * xz)
    rest = np.maximum(tr - lam_max, 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        prod = np.where(lam_max > 0.0, np.maximum(det, 0.0) / lam_max, 0.0)
        root = np.sqrt(np.maximum(rest * rest - 4.0 * prod, 0.0))
        lam_min = np.where(rest > 0.0, 2.0 * prod / np.where(rest > 0.0, rest + root, 1.0), 0.0)
        round_off = np.where(rest > 0.0, 1e-14 * lam_max * lam_max / np.where(rest > 0.0, rest, 1.0), 0.0)
        lam_min = lam_min * (1.0 - 1e-9) - round_off
    lam_min = np.clip(lam_min, 0.0, lam_max)
    return np.sqrt(lam_max + var), np.sqrt(lam_min + var)


def reference_front(cov6: np.ndarray, var: np.ndarray, lam_max: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """gradient_front's (sqrt A, sqrt B) front as the numpy pass computed it."""
    sqrt_a, sqrt_b = reference_rows(cov6, var, lam_max)
    step = math.log(SQRT_B_HI / SQRT_B_LO) / (LEVELS - 1)
    with np.errstate(divide="ignore"):
        k = np.floor(np.log(np.maximum(sqrt_b, 1e-300) / SQRT_B_LO) / step)
    k = np.clip(np.where(sqrt_b >= SQRT_B_LO, k + 1.0, 0.0), 0, LEVELS).astype(np.int64)
    level_b = np.concatenate([[0.0], SQRT_B_LO * np.exp(step * np.arange(LEVELS))])
    present = np.flatnonzero(np.bincount(k, minlength=LEVELS + 1))
    best_a = np.asarray(ndimage.maximum(sqrt_a, labels=k, index=present), dtype=np.float64)
    lb = np.minimum(level_b[present], np.asarray(ndimage.minimum(sqrt_b, labels=k, index=present)))
    run = np.maximum.accumulate(best_a)
    keep = np.ones(len(best_a), dtype=bool)
    keep[1:] = run[1:] > run[:-1]
    return best_a[keep] * (1.0 + 1e-12), lb[keep]


def test_front_rows_match_the_numpy_pass() -> None:
    m = make_scene("trained_100k", n_splats=20_000).map
    ix = SpatialIndex(m)
    rng = np.random.default_rng(1)
    cov6 = ix.data[:, 3:9]  # (a strided view, as front_of passes it)
    var = rng.uniform(0.0, 0.01, len(cov6))
    var[:100] = 0.0
    extra = np.array([[0.04, 0, 0, 0.04, 0, 0.04],  # round: lambda_min = lambda_max
                      [0.0, 0, 0, 0.0, 0, 0.0],  # a point: lambda_max = 0
                      [1e-6, 0, 0, 0.0, 0, 0.0]])  # a needle: rest = 0
    for c6, v, lam in ((cov6, var, (ix.s_geo_rows * (1.0 + 1e-9)) ** 2),
                       (cov6, var, _lambda_max(*(cov6[:, k] for k in range(6)))),
                       (extra, np.array([0.0, 1e-4, 0.0]), _lambda_max(*(extra[:, k] for k in range(6))))):
        a, b = np.empty(len(c6)), np.empty(len(c6))
        _front_rows(c6, v, lam, a, b)
        ra, rb = reference_rows(np.asarray(c6), v, lam)
        assert np.array_equal(a, ra) and np.array_equal(b, rb)
        front = gradient_front(c6, v, lam)
        fa, fb = reference_front(np.asarray(c6), v, lam)
        assert front.n_splats == len(c6)
        assert np.array_equal(front.sqrt_a, fa) and np.array_equal(front.sqrt_b, fb)
