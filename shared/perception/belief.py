"""The map belief: per-splat position variance from the Fisher information of the views taken.

Laplace approximation of the posterior over a splat's mean mu_i (docs/design/belief.md derives it):
    prior        mu_i ~ N(mu_hat_i, v0_i I)                      (v0 = the initial pos_var)
    likelihood   y = render(mu) + n,  n ~ N(0, sigma_y^2 I)      (RGB, and depth weighted as in
                                                                  shared.perception.fisher)
    posterior precision  Lambda_i = I / v0_i + F_i / sigma_y^2    (F_i = the diagonal Fisher of
                                                                  the means, unit pixel noise)
Isotropic collapse (the map stores one variance per splat), by default the mean precision
    1 / sigma_i^2 = 1 / v0_i + mean_a(H_i,a) / sigma_y^2  =  (H_mean,i + lambda_mean,i) / sigma_y^2
with H = sum of F over the views and lambda_mean,i = sigma_y^2 / v0_i (shared.perception.eig's lambda with
sigma0 = sqrt(v0)). It is linear in the precision, so it is a sufficient statistic: applying
views one at a time to the stored pos_var alone gives exactly the batch result
(`posterior_pos_var`). F >= 0, so sigma_i^2 <= v0_i: looking never makes a splat less certain,
and a splat no view sees keeps its variance bit for bit. The other collapses ("mean_variance":
the moment match, "max_variance": the largest axis variance) need the per-axis H and are
offered by `MapBelief` only.

Public face: `frustum_ids`, `posterior_pos_var`, `observe_pos_var` (stateless, what the map
store's "observation" op calls) and `MapBelief` (stateful: the accumulated Fisher, shared with
a `shared.perception.eig.FisherPrior` so that the EIG of candidate views is taken against the same H).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import cast

import numpy as np
import torch

from shared.maps.splatmap import SplatMap
from shared.perception.camera import Camera
from shared.perception.eig import SIGMA_Y, FisherPrior, ViewModel, default_lambdas
from shared.perception.fastraster import FastSplats, rasterize_fast
from shared.perception.fisher import DEFAULT_DEPTH_WEIGHT
from shared.perception.render import SplatTensors

COLLAPSES = ("mean_precision", "mean_variance", "max_variance")


def frustum_ids(camera: Camera, means: np.ndarray, margin_px: float = 8.0) -> np.ndarray:
    """Indices [K] of the splats whose centre projects within the image (+ margin) between near and far.

    means [N, 3]. A pre-cull only: splats outside get no Fisher (they are not seen), splats
    inside may still be occluded (the Fisher of those is ~0).
    """
    mu = np.asarray(means, dtype=np.float64)
    if mu.ndim != 2 or mu.shape[1] != 3:
        raise ValueError(f"means: expected shape [N, 3], got {list(mu.shape)}")
    uv, z = camera.project(mu)
    with np.errstate(invalid="ignore"):
        ok = ((z > camera.near) & (z < camera.far)
              & (uv[:, 0] >= -margin_px) & (uv[:, 0] <= camera.width + margin_px)
              & (uv[:, 1] >= -margin_px) & (uv[:, 1] <= camera.height + margin_px))
    return np.flatnonzero(ok).astype(np.int64)


def _collapse(prec_axes: np.ndarray, collapse: str) -> np.ndarray:
    """Per-axis precision [N, 3] (inf allowed) -> isotropic variance [N]."""
    with np.errstate(divide="ignore"):
        if collapse == "mean_precision":
            return np.asarray(1.0 / prec_axes.mean(1), dtype=np.float64)
        if collapse == "mean_variance":
            return np.asarray((1.0 / prec_axes).mean(1), dtype=np.float64)
        if collapse == "max_variance":
            return np.asarray(1.0 / prec_axes.min(1), dtype=np.float64)
    raise ValueError(f"collapse: expected one of {list(COLLAPSES)}, got {collapse!r}")


def posterior_pos_var(prior_var: np.ndarray, fisher_means: np.ndarray, sigma_y: float = SIGMA_Y) -> np.ndarray:
    """sigma^2 = 1 / (1 / v + mean_a F_a / sigma_y^2), bounded by v  ->  [N] float64.

    prior_var [N] >= 0 (0: a certain splat, stays 0); fisher_means [N, 3] >= 0, the diagonal
    Fisher of the means group in unit pixel noise (shared.perception.fisher). Recursive: applying two
    views one after the other equals applying their sum.
    """
    v = np.asarray(prior_var, dtype=np.float64).reshape(-1)
    F = np.asarray(fisher_means, dtype=np.float64)
    if F.shape != (len(v), 3):
        raise ValueError(f"fisher_means: expected shape [{len(v)}, 3], got {list(F.shape)}")
    if not (np.isfinite(v).all() and (v >= 0).all()):
        raise ValueError("prior_var: expected finite values >= 0")
    if not (np.isfinite(F).all() and (F >= 0).all()):
        raise ValueError("fisher_means: expected finite values >= 0")
    if not (math.isfinite(sigma_y) and sigma_y > 0):
        raise ValueError(f"sigma_y: expected a positive number, got {sigma_y}")
    with np.errstate(divide="ignore"):
        prec = 1.0 / v + F.mean(1) / sigma_y ** 2
        post = np.where(v > 0, 1.0 / prec, 0.0)
    return np.minimum(post, v)


@dataclass(frozen=True)
class Observation:
    """What one observed view did to the belief."""

    ids: np.ndarray  # [K] splats in the view frustum
    n_informed: int  # of those, splats whose variance decreased
    eig: float  # sum over ids and all 10 parameters of F / (H_before + lambda) (MapBelief only; else nan)
    mean_var_before: float  # mean pos_var over ids [m^2]
    mean_var_after: float


def means_fisher(m: SplatMap | SplatTensors | FastSplats, camera: Camera, ids: np.ndarray, *,
                 depth_weight: float = DEFAULT_DEPTH_WEIGHT, full: bool = False) -> torch.Tensor:
    """The diagonal Fisher of view `camera` for splats `ids`: [K, 3] (means) or [K, 10] if full.
    On the fused numba kernels in float64 (shared.perception.fastraster: the Fisher of
    shared.perception.render.rasterize, held together by tests/perception/test_fastraster.py;
    about 100x faster than the float32 torch path on the CPU). Pass a FastSplats to render the same
    map many times without converting it each time."""
    if len(ids) == 0:
        return torch.zeros((0, 10 if full else 3), dtype=torch.float64)
    r = rasterize_fast([camera], m, fisher_ids=np.asarray(ids, dtype=np.int64), depth_weight=depth_weight,
                       restrict=True)
    F = cast(torch.Tensor, r.fisher)[0].to(torch.float64)  # fisher_ids given: set
    return F if full else F[:, 0:3]


def observe_pos_var(m: SplatMap, camera: Camera, *, sigma_y: float = SIGMA_Y,
                    depth_weight: float = DEFAULT_DEPTH_WEIGHT) -> tuple[np.ndarray, Observation]:
    """The belief map m after observing view `camera`: (pos_var [N] float32, Observation).

    Stateless: the Fisher is taken on m's means, the prior is m.pos_var (zeros if None).
    """
    n = len(m)
    prior = np.zeros(n) if m.pos_var is None else m.pos_var.astype(np.float64)
    ids = frustum_ids(camera, m.means)
    F = np.zeros((n, 3))
    if len(ids):
        F[ids] = means_fisher(m, camera, ids, depth_weight=depth_weight).numpy()
    post = posterior_pos_var(prior, F, sigma_y).astype(np.float32)
    post = np.minimum(post, prior.astype(np.float32))  # float32 rounding never raises a variance
    before = float(prior[ids].mean()) if len(ids) else 0.0
    after = float(post[ids].mean()) if len(ids) else 0.0
    informed = int((post[ids] < prior[ids].astype(np.float32)).sum()) if len(ids) else 0
    return post, Observation(ids, informed, float("nan"), before, after)


class ViewPredictor:
    """The belief after n views from one pose, predicted before the robot flies there
    (shared.planning.lookpass): the Fisher of the means depends on the view and on the map's
    geometry (means, shapes, opacities, colours), not on pos_var, so it is rendered once per pose
    and n views from it add n times that Fisher (independent frames; the mean-precision update is
    linear: the same result as observe_pos_var applied n times, up to its float32 rounding)."""

    def __init__(self, view: ViewModel = ViewModel(), *, sigma_y: float = SIGMA_Y,
                 depth_weight: float = DEFAULT_DEPTH_WEIGHT, max_poses: int = 64) -> None:
        self.view = view
        self.sigma_y = float(sigma_y)
        self.depth_weight = float(depth_weight)
        self.max_poses = int(max_poses)
        self._fisher: dict[tuple[int, float, float, float, float], np.ndarray] = {}
        self._fast: tuple[np.ndarray, FastSplats] | None = None  # the last geometry's render arrays (its means held)
        self.renders = 0

    def _splats(self, m: SplatMap) -> FastSplats:
        """m's render arrays, converted once per geometry (a pos_var update keeps the means array)."""
        if self._fast is None or self._fast[0] is not m.means:
            self._fast = (m.means, FastSplats.from_splats(m))
        return self._fast[1]

    def fisher(self, m: SplatMap, position: np.ndarray, yaw: float) -> np.ndarray:  # -> [N, 3]
        """The diagonal Fisher of the means [N, 3] of one view from (position, yaw) (0 outside it)."""
        p = np.asarray(position, dtype=np.float64)
        key = (id(m.means), round(float(p[0]), 6), round(float(p[1]), 6), round(float(p[2]), 6), round(float(yaw), 9))
        got = self._fisher.get(key)
        if got is not None:
            return got
        camera = self.view.camera(p, float(yaw))
        ids = frustum_ids(camera, m.means)
        F = np.zeros((len(m), 3))
        if len(ids):
            F[ids] = means_fisher(self._splats(m), camera, ids, depth_weight=self.depth_weight).numpy()
        if len(self._fisher) >= self.max_poses:
            self._fisher.pop(next(iter(self._fisher)))
        self._fisher[key] = F
        self.renders += 1
        return F

    def __call__(self, m: SplatMap, position: np.ndarray, yaw: float, n_views: int = 1) -> np.ndarray:
        """pos_var [N] float32 of belief m after n_views views from (position, yaw)."""
        if n_views < 0:
            raise ValueError(f"n_views: expected a count >= 0, got {n_views}")
        prior = np.zeros(len(m)) if m.pos_var is None else m.pos_var.astype(np.float64)
        post = posterior_pos_var(prior, n_views * self.fisher(m, position, yaw), self.sigma_y).astype(np.float32)
        return np.minimum(post, prior.astype(np.float32))


class MapBelief:
    """The belief map of a run: fixed means, initial variance v0 [N] and accumulated Fisher H [N, 10].

    `fisher_prior` is a shared.perception.eig.FisherPrior whose H is this belief's H (the EIG of a
    candidate view is F / (H + lambda)); lambda of the means is sigma_y^2 / v0 (the median v0
    when v0 is not uniform: the EIG's lambda is one number per group).
    """

    def __init__(self, splat_map: SplatMap, initial_pos_var: float | np.ndarray, *, view: ViewModel = ViewModel(),
                 sigma_y: float = SIGMA_Y, depth_weight: float = DEFAULT_DEPTH_WEIGHT,
                 collapse: str = "mean_precision") -> None:
        n = len(splat_map)
        v0 = np.broadcast_to(np.asarray(initial_pos_var, dtype=np.float64), (n,)).copy()
        if not (np.isfinite(v0).all() and (v0 > 0).all()):
            raise ValueError("initial_pos_var: expected finite values > 0")
        if collapse not in COLLAPSES:
            raise ValueError(f"collapse: expected one of {list(COLLAPSES)}, got {collapse!r}")
        self.v0 = v0
        self.sigma_y = float(sigma_y)
        self.collapse = collapse
        self.view = view
        self.depth_weight = float(depth_weight)
        lam = default_lambdas(sigma_y, {"means": float(np.sqrt(np.median(v0)))})
        self.base = splat_map.with_pos_var(None)
        self.fisher_prior = FisherPrior(self.base, view=view, lam=lam, depth_weight=depth_weight)
        self.n_views = 0
        self.eig_total = 0.0
        self._map = self.base.with_pos_var(v0.astype(np.float32))

    @property
    def map(self) -> SplatMap:
        """The current belief as a SplatMap (means of the base map, pos_var of the belief)."""
        return self._map

    @property
    def H(self) -> torch.Tensor:  # [N, 10] float64 accumulated Fisher (unit pixel noise)
        return self.fisher_prior.H

    def pos_var(self) -> np.ndarray:
        """[N] float64: sigma^2 = collapse(1 / v0 + H_means / sigma_y^2), bounded by v0."""
        prec = 1.0 / self.v0[:, None] + self.H[:, 0:3].numpy() / self.sigma_y ** 2
        return np.asarray(np.minimum(_collapse(prec, self.collapse), self.v0), dtype=np.float64)

    def observe(self, camera: Camera) -> Observation:
        """Add view `camera`'s Fisher (splats in its frustum) to H and update the belief map."""
        ids = frustum_ids(camera, self.base.means)
        before = cast(np.ndarray, self._map.pos_var).astype(np.float64)  # with_pos_var set it
        eig = 0.0
        if len(ids):
            splats = self.fisher_prior.fast if self.fisher_prior.fast is not None else self.fisher_prior.splats
            F = means_fisher(splats, camera, ids, depth_weight=self.depth_weight, full=True)
            it = torch.as_tensor(ids)
            eig = float((F / (self.H[it] + self.fisher_prior.lam_row)).sum())
            self.H.index_add_(0, it, F)
        self.n_views += 1
        self.fisher_prior.n_views += 1
        self.eig_total += eig
        pv = self.pos_var().astype(np.float32)
        self._map = self.base.with_pos_var(np.minimum(pv, before.astype(np.float32)))
        after = cast(np.ndarray, self._map.pos_var)
        informed = int((after[ids] < before[ids].astype(np.float32)).sum()) if len(ids) else 0
        return Observation(ids, informed, eig, float(before[ids].mean()) if len(ids) else 0.0,
                           float(after[ids].mean()) if len(ids) else 0.0)

    def observe_pose(self, position: np.ndarray, yaw: float) -> Observation:  # position [3]
        return self.observe(self.view.camera(position, yaw))
