"""Risk-aware expected information gain (paper eq. 4, 8-10), next-best view and ascent directions.

EIG (FisherRF's diagonal form of eq. 4 / eq. 10), over the masked splats M only:
    I(pi, eta) = sum_{i in M} sum_theta F_i,theta(pi, eta) / (H_prior,i,theta + lambda_g(theta))
with F the diagonal Fisher of the candidate view (shared.perception.fisher; RGB + weighted depth) and
H_prior the sum of the Fisher of the views already taken (`FisherPrior.add_view`).

lambda per group is a Gaussian prior precision in the Laplace approximation, written in the
same noise units as F (F assumes unit pixel noise): lambda_g = (sigma_y / sigma0_g)^2 with
sigma_y = 0.05 (colour noise) and sigma0 = 0.05 m (means), 0.5 (log-scales), 1.0 (opacity
logit), 1.0 (SH DC). It changes with the parameter's units exactly as F does, so I is
invariant to re-scaling a parameter; FisherRF's constant 1e-6 is not, and with H_prior = 0
it makes every unseen splat's term ~1e6 F, i.e. I becomes a raw count of first sightings.

Mask (eq. 8-10): r_mask,k = beta1 exp(-beta2 r_min,k); splat i is masked iff
|mu_i - p_k| <= r_mask,k for some waypoint k.

Directions (Sec. IV-B): grad_pi I by central differences at a multi-pixel scale (default
0.1 m: the EIG is only piecewise smooth, autograd pose gradients are unreliable);
d_pi = grad / |grad| (horizontal for a ground robot). d_eta is a unit heading *reached* from
eta along the angular ascent (docs/references.md §1: with d_eta = the tangent gradient itself,
h_eta = <eta, d_eta> is identically zero): by default the best of a set of sampled headings
(the current one included, so h_eta = 1 when already best), or ("gradient") eta rotated by a
fixed step towards the sign of dI/dtheta.

Backends: "fisher" (above) and "proxy" (the authors' geometric stand-in):
    I(p, theta) = sum over the nearest 500 masked splats within 2.5 m of
                  exp(-d) exp(-d) sigma_i sigmoid(30 (FOV/2 - |wrap(bearing_i - theta)|)),  FOV 40 deg,
with sigma_i = sqrt(pos_var_i) of the map (1 where the map has none).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, cast

import numpy as np
import torch
from scipy.spatial import cKDTree
from scipy.stats import spearmanr

from shared.maps.splatmap import SplatMap
from shared.perception.camera import Camera
from shared.perception.fastraster import FastSplats, rasterize_fast
from shared.perception.fisher import DEFAULT_DEPTH_WEIGHT, unpack
from shared.perception.render import GROUPS, SplatTensors, rasterize

Mask = np.ndarray | torch.Tensor | Sequence[int] | None  # bool [N] mask or indices [K]; None = all splats

SIGMA_Y = 0.05
SIGMA0 = {"means": 0.05, "log_scales": 0.5, "opacity": 1.0, "color": 1.0}


def default_lambdas(sigma_y: float = SIGMA_Y, sigma0: dict[str, float] | None = None) -> dict[str, float]:
    s0 = dict(SIGMA0, **(sigma0 or {}))
    return {g: (sigma_y / s0[g]) ** 2 for g in GROUPS}


def _lambda_row(lam: dict[str, float]) -> torch.Tensor:
    row = torch.zeros(10, dtype=torch.float64)
    for g, s in GROUPS.items():
        v = float(lam[g])
        if not v > 0:
            raise ValueError(f"lam[{g!r}]: expected a positive number, got {v}")
        row[s] = v
    return row


def _as_ids(mask: Mask, n: int) -> np.ndarray:
    """bool [N] mask or index array or None (= all) -> sorted int64 index array."""
    if mask is None:
        return np.arange(n, dtype=np.int64)
    a = np.asarray(mask.cpu() if torch.is_tensor(mask) else mask)
    if a.dtype == bool:
        if a.shape != (n,):
            raise ValueError(f"mask: expected a bool array of shape [{n}], got {list(a.shape)}")
        return np.nonzero(a)[0]
    a = a.astype(np.int64).reshape(-1)
    if len(a) and (a.min() < 0 or a.max() >= n):
        raise ValueError(f"mask: index out of range [0, {n})")
    return a


# ---------------------------------------------------------------------------------------
# the risk mask (eq. 8-10)
# ---------------------------------------------------------------------------------------
def mask_radii(r_min: np.ndarray, beta1: float, beta2: float) -> np.ndarray:
    """r_mask = beta1 exp(-beta2 r_min)  [K]."""
    return beta1 * np.exp(-beta2 * np.asarray(r_min, dtype=np.float64))


def risk_mask(means: np.ndarray, waypoints: np.ndarray, r_min: np.ndarray, beta1: float, beta2: float,
              tree: cKDTree | None = None) -> np.ndarray:
    """bool [N]: splats whose mean lies in the union of balls B(p_k, beta1 exp(-beta2 r_min,k)).

    means [N, 3], waypoints [K, 3], r_min [K] (the AV@R margins from the safety barrier).
    A cKDTree over the means (pass one to reuse it) gives candidates within a slightly
    enlarged radius; the test |mu - p|^2 <= r^2 in float64 then decides, so the result is
    exactly the brute-force predicate.
    """
    mu = np.asarray(means, dtype=np.float64)
    wp = np.asarray(waypoints, dtype=np.float64).reshape(-1, 3)
    rm = np.asarray(r_min, dtype=np.float64).reshape(-1)
    if mu.ndim != 2 or mu.shape[1] != 3:
        raise ValueError(f"means: expected shape [N, 3], got {list(mu.shape)}")
    if rm.shape != (wp.shape[0],):
        raise ValueError(f"r_min: expected {wp.shape[0]} values (one per waypoint), got {rm.shape[0]}")
    if not (beta1 > 0 and beta2 >= 0):
        raise ValueError(f"beta1, beta2: expected beta1 > 0 and beta2 >= 0, got {beta1}, {beta2}")
    radii = mask_radii(rm, beta1, beta2)
    out = np.zeros(len(mu), dtype=bool)
    if len(mu) == 0 or len(wp) == 0:
        return out
    tree = cKDTree(mu) if tree is None else tree
    for p, r in zip(wp, radii):
        cand = np.asarray(tree.query_ball_point(p, r * (1 + 1e-9) + 1e-12), dtype=np.int64)
        if len(cand):
            d2 = ((mu[cand] - p) ** 2).sum(1)
            out[cand[d2 <= r * r]] = True
    return out


# ---------------------------------------------------------------------------------------
# EIG backends
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ViewModel:
    """How a pose (position, yaw) becomes a camera."""

    width: int = 64
    height: int = 48
    fov_x_deg: float = 60.0
    pitch: float = 0.0
    near: float = 0.05
    far: float = 20.0

    def camera(self, position: np.ndarray, yaw: float) -> Camera:  # position [3]
        return Camera.looking(position, float(yaw), width=self.width, height=self.height, fov_x_deg=self.fov_x_deg,
                              pitch=self.pitch, near=self.near, far=self.far)


ENGINES = ("numba", "torch")


class FisherPrior:
    """Accumulated Fisher H_prior [N, 10] of the views taken, and the Fisher EIG of candidate views.

    engine: "numba" (default; shared.perception.fastraster, the fused CPU kernels, float64) or "torch"
    (shared.perception.render.rasterize, batched tensors in `dtype`, any device). Both compute the same
    Fisher; tests hold them together.
    """

    backend = "fisher"

    def __init__(self, splats: SplatMap | SplatTensors, *, view: ViewModel = ViewModel(),
                 lam: dict[str, float] | None = None, h_init: float | np.ndarray = 0.0,
                 depth_weight: float = DEFAULT_DEPTH_WEIGHT, bg: Sequence[float] | np.ndarray = (0.0, 0.0, 0.0),
                 dtype: torch.dtype = torch.float32, max_views_per_batch: int = 16, engine: str = "numba",
                 keep_splats: bool = True) -> None:
        if engine not in ENGINES:
            raise ValueError(f"engine: expected one of {list(ENGINES)}, got {engine!r}")
        if not keep_splats and engine != "numba":
            raise ValueError(f"keep_splats=False: only the numba engine renders without the tensors, got {engine!r}")
        self.engine = engine
        tensors = splats if isinstance(splats, SplatTensors) else SplatTensors.from_map(splats, dtype=dtype)
        self.fast = FastSplats.from_splats(tensors) if engine == "numba" else None
        # keep_splats=False drops the tensors once the numba constants are made (56 bytes a splat:
        # the eig service's crop of a big map needs the constants only)
        self._splats: SplatTensors | None = tensors if keep_splats else None
        n = tensors.n
        self.view = view
        self.lam = default_lambdas() if lam is None else dict(lam)
        self.lam_row = _lambda_row(self.lam)
        h0 = np.broadcast_to(np.asarray(h_init, dtype=np.float64), (n, 10))
        if (h0 < 0).any() or not np.isfinite(h0).all():
            raise ValueError("h_init: expected finite non-negative values")
        self.H = torch.as_tensor(np.array(h0), dtype=torch.float64)
        self.depth_weight = float(depth_weight)
        self.bg = bg
        self.max_views_per_batch = int(max_views_per_batch)
        self.n_views = 0

    @property
    def splats(self) -> SplatTensors:
        if self._splats is None:
            raise RuntimeError("this FisherPrior was made with keep_splats=False: it holds no splat tensors")
        return self._splats

    @property
    def n(self) -> int:
        return self.fast.n if self.fast is not None else self.splats.n

    def fisher(self, cams: list[Camera], ids: np.ndarray, timings: dict[str, float] | None = None,
               restrict: bool = True) -> torch.Tensor:
        """[V, F, 10] Fisher of the splats `ids` in each camera (batched)."""
        if self.fast is not None:  # fisher_ids given: the result's fisher is set
            return cast(torch.Tensor, rasterize_fast(cams, self.fast, bg=self.bg, fisher_ids=ids,
                                                     depth_weight=self.depth_weight, restrict=restrict,
                                                     timings=timings).fisher)
        out: list[torch.Tensor] = []
        idt = torch.as_tensor(ids, dtype=torch.int64)
        for s in range(0, len(cams), self.max_views_per_batch):
            r = rasterize(cams[s:s + self.max_views_per_batch], self.splats, bg=self.bg, fisher_ids=idt,
                          depth_weight=self.depth_weight, restrict=restrict, timings=timings)
            out.append(cast(torch.Tensor, r.fisher))  # fisher_ids given: set
        return torch.cat(out, 0)

    def add_view(self, camera: Camera, mask: Mask = None) -> None:
        """H_prior += F(camera) for the splats in `mask` (None: all)."""
        ids = _as_ids(mask, self.n)
        F = self.fisher([camera], ids)[0]
        self.H.index_add_(0, torch.as_tensor(ids), F)
        self.n_views += 1

    def eig_of_cameras(self, cams: list[Camera], mask: Mask = None, timings: dict[str, float] | None = None,
                       per_group: bool = False) -> np.ndarray | tuple[np.ndarray, dict[str, np.ndarray]]:
        """EIG [V] of each camera (and, with per_group, {group: [V]})."""
        ids = _as_ids(mask, self.n)
        if len(ids) == 0:
            z = np.zeros(len(cams))
            return (z, {g: z.copy() for g in GROUPS}) if per_group else z
        F = self.fisher(cams, ids, timings)
        ratio = F / (self.H[torch.as_tensor(ids)] + self.lam_row)[None]
        tot = ratio.sum((1, 2)).numpy()
        if per_group:
            return tot, {g: v.sum((1, 2)).numpy() for g, v in unpack(ratio).items()}
        return tot

    def eig(self, camera: Camera, mask: Mask = None) -> float:
        """I = sum_{i in mask} sum_theta F / (H_prior + lambda)."""
        return float(cast(np.ndarray, self.eig_of_cameras([camera], mask))[0])  # per_group=False: [V]

    def eig_many(self, positions: np.ndarray, yaws: np.ndarray | Sequence[float], mask: Mask = None,
                 timings: dict[str, float] | None = None) -> np.ndarray:
        """EIG of the poses (positions [V, 3], yaws [V]) through `self.view`."""
        cams = [self.view.camera(p, y) for p, y in zip(np.asarray(positions, float), np.asarray(yaws, float))]
        return cast(np.ndarray, self.eig_of_cameras(cams, mask, timings))  # per_group=False: [V]


class ProxyEIG:
    """The authors' geometric EIG proxy (see the module docstring)."""

    backend = "proxy"

    def __init__(self, means: np.ndarray, sigma: np.ndarray | None = None, *, fov_deg: float = 40.0,
                 radius: float = 2.5, k_nearest: int = 500, sharpness: float = 30.0) -> None:
        self.means = np.asarray(means, dtype=np.float64)
        self.sigma = np.ones(len(self.means)) if sigma is None else np.asarray(sigma, dtype=np.float64)
        if self.sigma.shape != (len(self.means),):
            raise ValueError(f"sigma: expected shape [{len(self.means)}], got {list(self.sigma.shape)}")
        self.half_fov = math.radians(fov_deg) / 2
        self.radius, self.k, self.sharpness = float(radius), int(k_nearest), float(sharpness)
        self._cache: tuple[bytes, np.ndarray, cKDTree] | None = None

    @staticmethod
    def from_map(m: SplatMap, **kw: Any) -> ProxyEIG:
        sigma = None if m.pos_var is None else np.sqrt(m.pos_var.astype(np.float64))
        return ProxyEIG(m.means, sigma, **kw)

    @property
    def n(self) -> int:
        return len(self.means)

    def _tree(self, ids: np.ndarray) -> tuple[np.ndarray, cKDTree | None]:
        key = ids.tobytes()
        if self._cache is None or self._cache[0] != key:
            self._cache = (key, ids, cKDTree(self.means[ids]) if len(ids) else None)
        return self._cache[1], self._cache[2]

    def eig_many(self, positions: np.ndarray, yaws: np.ndarray | Sequence[float], mask: Mask = None,
                 timings: dict[str, float] | None = None) -> np.ndarray:
        ids, tree = self._tree(_as_ids(mask, self.n))
        P = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        th = np.asarray(yaws, dtype=np.float64).reshape(-1)
        out = np.zeros(len(P))
        if tree is None:
            return out
        k = min(self.k, len(ids))
        d, j = tree.query(P, k=k, distance_upper_bound=self.radius)
        d, j = d.reshape(len(P), k), j.reshape(len(P), k)
        ok = np.isfinite(d)
        jj = np.where(ok, j, 0)
        g = ids[jj]
        diff = self.means[g] - P[:, None, :]
        bearing = np.arctan2(diff[..., 1], diff[..., 0])
        dang = np.abs((bearing - th[:, None] + np.pi) % (2 * np.pi) - np.pi)
        fov = 1.0 / (1.0 + np.exp(-self.sharpness * (self.half_fov - dang)))
        dd = np.where(ok, d, 0.0)
        term = np.exp(-dd) * np.exp(-dd) * self.sigma[g] * fov
        return np.asarray(np.where(ok, term, 0.0).sum(1), dtype=np.float64)

    def eig(self, camera: Camera, mask: Mask = None) -> float:
        return float(self.eig_many(camera.position[None], [camera.yaw], mask)[0])


# ---------------------------------------------------------------------------------------
# next-best view and directions
# ---------------------------------------------------------------------------------------
class EIGField(Protocol):
    """What the next-best-view and direction helpers take: FisherPrior or ProxyEIG."""

    backend: str

    @property
    def n(self) -> int: ...

    def eig_many(self, positions: np.ndarray, yaws: np.ndarray | Sequence[float], mask: Mask = None,
                 timings: dict[str, float] | None = None) -> np.ndarray: ...


@dataclass
class NBVResult:
    position: np.ndarray  # [3]
    yaw: float
    eig: float
    positions: np.ndarray  # [C, 3] candidates
    yaws: np.ndarray  # [C]
    eigs: np.ndarray  # [C]


def candidate_poses(position: np.ndarray, yaw: float, radius: float = 0.5, n_positions: int = 8, n_headings: int = 8,
                    height: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Positions on a disc (the current one and a sunflower spiral) x headings (the current one first)."""
    p0 = np.asarray(position, dtype=np.float64).reshape(3)
    z = p0[2] if height is None else float(height)
    k = np.arange(1, n_positions + 1)
    r = radius * np.sqrt(k / n_positions)
    a = k * math.pi * (3 - math.sqrt(5))
    pos = np.vstack([[p0[0], p0[1], z], np.c_[p0[0] + r * np.cos(a), p0[1] + r * np.sin(a), np.full(n_positions, z)]])
    heads = yaw + 2 * math.pi * np.arange(n_headings) / max(n_headings, 1)
    P = np.repeat(pos, len(heads), axis=0)
    Y = np.tile(heads, len(pos))
    return P, Y


def next_best_view(field: EIGField, position: np.ndarray, yaw: float, mask: Mask = None, *, radius: float = 0.5,
                   n_positions: int = 8, n_headings: int = 8, height: float | None = None) -> NBVResult:
    """The best of the sampled candidate poses near the current state, by the field's EIG."""
    P, Y = candidate_poses(position, yaw, radius, n_positions, n_headings, height)
    e = np.asarray(field.eig_many(P, Y, mask), dtype=np.float64)
    b = int(np.argmax(e))
    return NBVResult(position=P[b], yaw=float(Y[b]), eig=float(e[b]), positions=P, yaws=Y, eigs=e)


@dataclass
class Directions:
    d_pi: np.ndarray  # [3] unit spatial ascent direction (horizontal when planar)
    d_eta: np.ndarray  # [3] unit heading to turn towards
    grad_norm: float  # |grad_pi I|
    eig: float  # I at the current pose
    n_masked: int
    dI_dtheta: float  # central-difference angular derivative
    backend: str = "fisher"
    timings: dict[str, float] = field(default_factory=dict)

    def h_eta(self, eta: np.ndarray) -> float:
        return float(np.dot(eta, self.d_eta))


def _unit_heading(yaw: float) -> np.ndarray:
    return np.array([math.cos(yaw), math.sin(yaw), 0.0])


def info_directions(field: EIGField, position: np.ndarray, yaw: float, mask: Mask = None, *, step_pos: float = 0.1,
                    step_yaw: float = 0.05, heading_offsets: Sequence[float] = (-1.2, -0.6, -0.3, 0.3, 0.6, 1.2),
                    heading_mode: str = "sampled",
                    heading_step: float = 0.3, planar: bool = True) -> Directions:
    """d_pi, |grad_pi I|, d_eta at (position, yaw) from one batch of EIG evaluations.

    Poses: the current one, +-step_pos along x, y (and z unless planar), yaw +-step_yaw, and
    yaw + each heading offset (sampled mode). Defaults respect the multi-pixel scale
    (>= 0.1 m, >= 0.05 rad): at 64 px and 60 deg one pixel is ~0.016 rad.
    """
    if not (step_pos > 0 and step_yaw > 0):
        raise ValueError(f"step_pos, step_yaw: expected positive steps, got {step_pos}, {step_yaw}")
    if heading_mode not in ("sampled", "gradient"):
        raise ValueError(f"heading_mode: expected 'sampled' or 'gradient', got {heading_mode!r}")
    t0 = time.perf_counter()
    p0 = np.asarray(position, dtype=np.float64).reshape(3)
    axes = 2 if planar else 3
    P, Y = [p0], [yaw]
    for a in range(axes):
        for s in (1.0, -1.0):
            p = p0.copy()
            p[a] += s * step_pos
            P.append(p)
            Y.append(yaw)
    P += [p0, p0]
    Y += [yaw + step_yaw, yaw - step_yaw]
    offs = list(heading_offsets) if heading_mode == "sampled" else []
    P += [p0] * len(offs)
    Y += [yaw + o for o in offs]
    n_masked = len(_as_ids(mask, field.n))
    tm: dict[str, float] = {}
    e = np.asarray(field.eig_many(np.array(P), np.array(Y), mask, timings=tm), dtype=np.float64)
    grad = np.zeros(3)
    for a in range(axes):
        grad[a] = (e[1 + 2 * a] - e[2 + 2 * a]) / (2 * step_pos)
    gn = float(np.linalg.norm(grad))
    eta = _unit_heading(yaw)
    d_pi = grad / gn if gn > 0 else eta.copy()
    j = 1 + 2 * axes
    dth = float((e[j] - e[j + 1]) / (2 * step_yaw))
    if heading_mode == "sampled":
        cand_yaw = np.array([yaw] + [yaw + o for o in offs])
        cand_e = np.concatenate([[e[0]], e[j + 2:]])
        best = int(np.argmax(cand_e))  # ties keep the current heading
        d_eta = _unit_heading(float(cand_yaw[best]))
    else:
        d_eta = _unit_heading(yaw + math.copysign(heading_step, dth)) if dth != 0 else eta.copy()
    total = time.perf_counter() - t0
    tm["differences"] = total - sum(tm.values())
    tm["total"] = total
    return Directions(d_pi=d_pi, d_eta=d_eta, grad_norm=gn, eig=float(e[0]), n_masked=n_masked, dI_dtheta=dth,
                      backend=field.backend, timings=tm)


def compare_backends(a: EIGField, b: EIGField, positions: np.ndarray, yaws: np.ndarray, mask: Mask = None
                     ) -> tuple[float, float, np.ndarray, np.ndarray]:
    """Spearman rank correlation of two EIG fields over candidate poses -> (rho, pvalue, eig_a, eig_b)."""
    ea = np.asarray(a.eig_many(positions, yaws, mask), dtype=np.float64)
    eb = np.asarray(b.eig_many(positions, yaws, mask), dtype=np.float64)
    res = spearmanr(ea, eb)
    return float(res.statistic), float(res.pvalue), ea, eb


def make_field(backend: str, m: SplatMap, **kw: Any) -> FisherPrior | ProxyEIG:
    """'fisher' -> FisherPrior(m, **kw); 'proxy' -> ProxyEIG.from_map(m, **kw)."""
    if backend == "fisher":
        return FisherPrior(m, **kw)
    if backend == "proxy":
        return ProxyEIG.from_map(m, **kw)
    raise ValueError(f"backend: expected 'fisher' or 'proxy', got {backend!r}")
