"""Trained-like stand-ins and the real donut (see docs/reference/scenes.md, "Trained-like scenes").

The paper's maps are splatfacto checkpoints that are not available here. The trained-like
scenes (`trained_100k` ... `trained_6m`) are fields of clutter whose splats' sizes, anisotropy
and opacity are drawn from a fit to the real Mip-Splatting donut x20 (`TRAINED_QUANTILES`,
`TRAINED_CORR`; `donut_statistics` recomputes them), and offset from the surfaces as trained
splats are. `donut` and `donut_tiled` are the real capture itself (the data file
donut_mip_splatting.ply, found through shared.maps.data). `scene_from_map` makes a `Scene`
around any loaded map.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree
from scipy.special import ndtr

from shared.maps.data import DONUT_PLY_NAME, data_path, missing_reason
from shared.maps.ply import read_ply
from shared.maps.scenes.builder import CLEARANCE, KIND_OBJECT, Scene, SceneBuilder
from shared.maps.scenes.primitives import (
    BURY,
    GRASS,
    TWO_PI,
    Cylinder,
    Ellipsoid,
    Rect,
    normal_quats,
    rot_z,
    standing_box,
)
from shared.maps.splatmap import SplatMap

__all__ = ["DONUT_SCALE", "TRAINED_P", "TRAINED_QUANTILES", "TRAINED_CORR", "TRAINED_DENSITY", "TRAINED_OFFSET",
           "TRAINED_SIZES", "TRAINED_BUILDERS", "TRAINED_SCENE_NAMES", "donut_statistics", "overlap_statistics",
           "load_donut", "scene_from_map"]

DONUT_SCALE = 20.0  # the donut is ~0.2 m across; x20 makes it a ~4 m scene

# Fit to the donut x20 (`donut_statistics(load_donut())`): quantiles at probabilities
# TRAINED_P of log s_max [log m], s_mid / s_max, s_min / s_mid and logit(opacity), and the
# correlation of their normal scores (a Gaussian copula). Sizes are drawn from these.
TRAINED_P = (0, 0.001, 0.005, 0.01, 0.025, 0.05, 0.1, 0.15, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.85,
             0.9, 0.95, 0.975, 0.99, 0.995, 0.999, 1)
TRAINED_QUANTILES = {
    "log_smax": (-6.295, -5.3598, -5.2223, -5.162, -5.0617, -4.9231, -4.5743, -4.2929, -4.0555, -3.6891,
                 -3.3093, -2.97, -2.6972, -2.4442, -2.1226, -1.9203, -1.6881, -1.4195, -1.2223, -1.0252,
                 -0.9406, -0.7775, -0.3814),
    "mid_over_max": (0.0164, 0.0285, 0.0398, 0.0475, 0.0633, 0.0821, 0.1125, 0.1393, 0.1646, 0.2113, 0.2609,
                     0.3159, 0.3796, 0.4615, 0.5677, 0.6427, 0.7333, 0.8438, 0.9088, 0.9585, 0.9772, 0.9956,
                     1.0),
    "min_over_mid": (0.0122, 0.0198, 0.0261, 0.0306, 0.039, 0.0491, 0.066, 0.0808, 0.0979, 0.1412, 0.2014,
                     0.2716, 0.3428, 0.4171, 0.5106, 0.5758, 0.6651, 0.793, 0.8857, 0.9543, 0.9763, 0.9957,
                     1.0),
    "logit_opacity": (-6.5372, -5.8061, -5.5942, -5.5575, -5.5395, -3.895, -2.5548, -1.866, -1.328, -0.4925,
                      0.1008, 0.6161, 1.1508, 1.7912, 2.5054, 3.0605, 3.7759, 4.9328, 5.995, 6.848, 7.3421,
                      7.9406, 8.8809),
}
TRAINED_CORR = ((1.0, -0.282, -0.447, 0.309), (-0.282, 1.0, -0.233, 0.331),
                (-0.447, -0.233, 1.0, -0.011), (0.309, 0.331, -0.011, 1.0))
TRAINED_DENSITY = 5000.0  # surface sample points per m^2 (fitted: overlap statistics, see docs)
TRAINED_OFFSET = 1.0  # a splat sits TRAINED_OFFSET * s_max * |N(0, 1)| off its surface, outwards
TRAINED_SIZES = {"trained_100k": 100_000, "trained_500k": 500_000, "trained_1m": 1_000_000,
                 "trained_2m": 2_000_000, "trained_6m": 6_000_000}


def donut_statistics(splat_map: SplatMap) -> dict[str, Any]:
    """The statistics the trained-like scenes are fitted to (docs/reference/scenes.md): quantiles at
    TRAINED_P of log s_max, s_mid/s_max, s_min/s_mid and logit(opacity), the correlation of
    their normal scores, and overlap statistics of the centres."""
    from scipy.stats import norm  # (here: scipy.stats takes ~0.3 s to import, and only the fit needs it)

    sc = np.sort(splat_map.scales, axis=1)
    cols = {"log_smax": np.log(sc[:, 2]), "mid_over_max": sc[:, 1] / sc[:, 2],
            "min_over_mid": sc[:, 0] / sc[:, 1], "logit_opacity": splat_map.opacity_logits.astype(np.float64)}
    n = len(splat_map)
    z = [norm.ppf((np.argsort(np.argsort(v, kind="stable"), kind="stable") + 0.5) / n) for v in cols.values()]
    out: dict[str, Any] = {k: np.quantile(v, TRAINED_P) for k, v in cols.items()}
    out["corr"] = np.corrcoef(np.stack(z))
    out.update(overlap_statistics(splat_map))
    return out


def overlap_statistics(splat_map: SplatMap, n_probe: int = 5000, seed: int = 0) -> dict[str, float]:
    """How splats overlap: median nearest-neighbour distance of the centres, median of
    s_max / that distance, and the median number of centres within s_max of a centre
    (on n_probe random splats)."""
    mu = splat_map.means.astype(np.float64)
    smax = splat_map.scales.max(axis=1)
    tree = cKDTree(mu)
    probe = np.random.default_rng(seed).choice(len(mu), size=min(n_probe, len(mu)), replace=False)
    d, _ = tree.query(mu[probe], k=2)
    nn = d[:, 1]
    within = np.array([len(v) - 1 for v in tree.query_ball_point(mu[probe], smax[probe])])
    return {"nn_median": float(np.median(nn)),
            "smax_over_nn_median": float(np.median(smax[probe] / np.maximum(nn, 1e-12))),
            "neighbours_within_smax_median": float(np.median(within))}


def _trained_attributes(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Sorted scales [n, 3] (min, mid, max) and opacities [n] drawn from the donut fit."""
    z = rng.standard_normal((n, 4)) @ np.linalg.cholesky(np.asarray(TRAINED_CORR)).T
    u = _std_normal_cdf(z)
    q = TRAINED_QUANTILES
    smax = np.exp(np.interp(u[:, 0], TRAINED_P, q["log_smax"]))
    smid = smax * np.interp(u[:, 1], TRAINED_P, q["mid_over_max"])
    smin = smid * np.interp(u[:, 2], TRAINED_P, q["min_over_mid"])
    opac = 1.0 / (1.0 + np.exp(-np.interp(u[:, 3], TRAINED_P, q["logit_opacity"])))
    return np.stack([smin, smid, smax], axis=1), opac


def _std_normal_cdf(z: np.ndarray) -> np.ndarray:
    return np.asarray(ndtr(z), dtype=np.float64)


def _circle_radius(means: np.ndarray, fly_height: float, margin: float) -> float:
    """Smallest radius (rounded up to 0.1 m) of the circle at fly_height that keeps `margin`
    from every centre in `means`."""
    dz = np.abs(means[:, 2] - fly_height)
    near = dz < margin
    rho = np.hypot(means[:, 0], means[:, 1])
    r = float(np.max(rho[near] + np.sqrt(margin ** 2 - dz[near] ** 2))) if near.any() else margin
    return math.ceil(r * 10) / 10


def _trained(seed: int = 0, *, n_splats: int = 100_000, density: float = TRAINED_DENSITY,
             offset: float = TRAINED_OFFSET, fly_height: float = 1.0, name: str = "trained") -> Scene:
    """Trained-like stand-in: a field of clutter (boxes, cylinders, ellipsoids on a jittered
    lattice of ~2.8 m pitch) on a square ground, its side chosen for `n_splats`, sampled at
    `density` points per m^2; each point becomes a splat with sizes, anisotropy and opacity
    drawn from the donut fit, flat along the surface (its smallest axis on the normal) and
    pushed off the surface by offset * s_max * |N(0, 1)| (large splats float off surfaces,
    as in the donut)."""
    rng = np.random.default_rng(seed)
    pitch = 2.8
    area_per_site = 1.25  # surface area per m^2 of ground, solids' insides removed (measured)
    side = math.sqrt(1.05 * n_splats / (density * area_per_site))  # a few too many points: a random
    n_side = max(1, int(round(side / pitch)))                          # subset of n_splats is kept
    pitch = side / n_side
    b = SceneBuilder(seed + 1, density)
    b.add(Rect((0.0, 0.0, 0.0), (side, side)), GRASS, ground=True)
    for i in range(n_side):
        for j in range(n_side):
            x = (i + 0.5) * pitch - side / 2 + rng.uniform(-0.5, 0.5)
            y = (j + 0.5) * pitch - side / 2 + rng.uniform(-0.5, 0.5)
            site = rng.integers(4)
            col = rng.uniform(0.2, 0.8, 3)
            if site == 0:
                b.add(standing_box(x, y, (rng.uniform(0.4, 1.2), rng.uniform(0.4, 1.2), rng.uniform(0.8, 2.5)),
                                    rng.uniform(0, TWO_PI)), col)
            elif site == 1:
                h = rng.uniform(1.0, 3.5)
                b.add(Cylinder((x, y, (h - BURY) / 2), rng.uniform(0.1, 0.35), h + BURY, caps=(False, True)), col)
            elif site == 2:
                r = rng.uniform(0.3, 0.7)
                b.add(Ellipsoid((x, y, r * 0.8), (r, r * rng.uniform(0.8, 1.2), r)), col)
            # site 3: an empty site (open ground)
    pts, nrm, rgb, kind = b._surfaces()
    if len(pts) > n_splats:
        keep = np.sort(rng.choice(len(pts), size=n_splats, replace=False))
        pts, nrm, rgb, kind = pts[keep], nrm[keep], rgb[keep], kind[keep]
    # the sample points are the surfaces; each splat is offset outwards according to its size
    n = len(pts)
    scales, opac = _trained_attributes(rng, n)
    normal_q = normal_quats(nrm, rng)
    shift = offset * scales[:, 2] * np.abs(rng.standard_normal(n))
    means = pts + nrm * shift[:, None]
    # thin axis along the normal (local z), the two in-plane axes in random order
    swap = rng.uniform(size=n) < 0.5
    s_xy = np.where(swap[:, None], scales[:, [2, 1]], scales[:, [1, 2]])
    sc = np.stack([s_xy[:, 0], s_xy[:, 1], scales[:, 0]], axis=1)
    rgb = np.clip(rgb + rng.normal(0.0, 0.04, (n, 3)), 0.02, 0.98)
    splat_map = SplatMap.from_activated(means=means, quats=normal_q, scales=sc, opacities=opac, rgb=rgb)
    margin = CLEARANCE + 0.1
    start_radius = _circle_radius(means[kind == KIND_OBJECT], fly_height, margin)
    # antipodal_pairs also needs the circle clear of (offset) ground splats: fly_height does that
    lo, hi = means.min(axis=0), means.max(axis=0)
    lo = np.minimum(lo, [-start_radius, -start_radius, 0.0])
    hi = np.maximum(hi, [start_radius, start_radius, fly_height])
    return Scene(name=name, map=splat_map, world_min=np.array([lo[0] - 0.5, lo[1] - 0.5, min(lo[2], 0.0)]),
                 world_max=hi + 0.5, fly_height=float(fly_height), start_radius=float(start_radius),
                 description=f"trained-like stand-in: {len(splat_map)} splats, clutter on a {side:.1f} m square, "
                             f"sizes/anisotropy/opacity fitted to the donut x{DONUT_SCALE:g}",
                 kinds=kind.astype(np.int8), spacing=1.0 / math.sqrt(density))


def load_donut(path: str | Path | None = None) -> SplatMap:
    """The real Mip-Splatting donut (45,624 splats) scaled x20 and centred on the origin; `path`
    (default: the data file, shared.maps.data.data_path(DONUT_PLY_NAME))."""
    p = Path(path) if path is not None else data_path(DONUT_PLY_NAME)
    if not p.exists():
        raise FileNotFoundError(f"the donut PLY is missing: {p} (the donut scenes need it: "
                                f"{missing_reason(DONUT_PLY_NAME) or 'pass its path'})")
    raw = read_ply(p)
    centre = 0.5 * (raw.means.min(axis=0).astype(np.float64) + raw.means.max(axis=0).astype(np.float64))
    return read_ply(p, scale=DONUT_SCALE, translation=-DONUT_SCALE * centre)


def _donut_scene(name: str, splat_map: SplatMap, fly_height: float, description: str,
                 center: tuple[float, float] = (0.0, 0.0)) -> Scene:
    margin = CLEARANCE + 0.1
    m = splat_map.means.astype(np.float64)
    rel = m - [center[0], center[1], 0.0]
    start_radius = _circle_radius(rel, fly_height, margin)
    lo, hi = m.min(axis=0), m.max(axis=0)
    lo = np.minimum(lo, [center[0] - start_radius, center[1] - start_radius, lo[2]])
    hi = np.maximum(hi, [center[0] + start_radius, center[1] + start_radius, fly_height])
    return Scene(name=name, map=splat_map, world_min=lo - 0.5, world_max=hi + 0.5, fly_height=float(fly_height),
                 start_radius=float(start_radius), description=description,
                 kinds=np.full(len(splat_map), KIND_OBJECT, np.int8), center=tuple(map(float, center)))


def scene_from_map(name: str, splat_map: SplatMap, fly_height: float | None = None) -> Scene:
    """A `Scene` around any map (a loaded PLY), so `antipodal_pairs` gives it starts and goals:
    centred on its bounds in x, y, flying at `fly_height` (default: the middle of its z extent, at
    least 0.3 m above its lowest splat), the start circle just outside the splats near that height."""
    if len(splat_map) == 0:
        raise ValueError(f"{name}: the map has no splats")
    m = splat_map.means.astype(np.float64)
    lo, hi = m.min(axis=0), m.max(axis=0)
    z = float(max(0.5 * (lo[2] + hi[2]), lo[2] + 0.3)) if fly_height is None else float(fly_height)
    center = (float(0.5 * (lo[0] + hi[0])), float(0.5 * (lo[1] + hi[1])))
    return _donut_scene(name, splat_map, z, f"{name}: a loaded map, flown at z = {z:.2f} m", center)


def _donut(seed: int = 0, *, fly_height: float = 0.3, path: str | Path | None = None) -> Scene:
    return _donut_scene("donut", load_donut(path), fly_height,
                        f"the real Mip-Splatting donut x{DONUT_SCALE:g}, centred on the origin (not z = 0 ground)")


def _donut_tiled(seed: int = 0, *, nx: int = 4, ny: int = 3, pitch: float = 4.5, fly_height: float = 0.3,
                 path: str | Path | None = None) -> Scene:
    """nx * ny copies of the donut x20 on a grid of `pitch` [m] (copy k turned by k * 90 deg
    about z so neighbours differ), centred on the origin."""
    base = load_donut(path)
    parts = []
    for i in range(nx):
        for j in range(ny):
            k = i * ny + j
            R = rot_z(k * math.pi / 2)
            t = np.array([(i - (nx - 1) / 2) * pitch, (j - (ny - 1) / 2) * pitch, 0.0])
            parts.append(base.transformed(rotation=R, translation=t))
    cat: dict[str, Any] = {f: np.concatenate([getattr(p, f) for p in parts])
           for f in ("means", "quats", "log_scales", "opacity_logits", "sh_dc")}
    tiled = SplatMap(**cat)
    return _donut_scene("donut_tiled", tiled, fly_height,
                        f"{nx} x {ny} copies of the donut x{DONUT_SCALE:g} at {pitch} m pitch "
                        f"({len(tiled)} splats), centred on the origin")


def _trained_builder(name: str, n: int) -> Callable[..., Scene]:
    def build(seed: int = 0, *, n_splats: int = n, density: float = TRAINED_DENSITY, offset: float = TRAINED_OFFSET,
              fly_height: float = 1.0) -> Scene:
        return _trained(seed, n_splats=n_splats, density=density, offset=offset, fly_height=fly_height, name=name)
    return build


# the registry's entries for these scenes (shared.maps.scenes.catalogue; the donut ones need the PLY)
TRAINED_BUILDERS: dict[str, Callable[..., Scene]] = {name: _trained_builder(name, n)
                                                     for name, n in TRAINED_SIZES.items()}
TRAINED_BUILDERS.update({"donut": _donut, "donut_tiled": _donut_tiled})
TRAINED_SCENE_NAMES: tuple[str, ...] = tuple(TRAINED_BUILDERS)
