"""The scene and its builder: `Scene` (a map with its bounds, fly height and start circle),
`SceneBuilder` (collects primitives, samples splats lying flat on them, adds floaters) and
`antipodal_pairs` (start/goal pairs on a scene's start circle).

Splats lie ON surfaces, each one flat along the surface normal (scale along the normal
NORMAL_FACTOR x the in-plane scale), with an in-plane scale of IN_PLANE_FACTOR x the local
spacing and mostly high opacity (0.6-1.0), plus ~1% floaters (small, isotropic, faint, in free
space). The primitives are in shared.maps.scenes.primitives.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import cast

import numpy as np
from scipy.spatial import cKDTree

from shared.maps.scenes.primitives import TWO_PI, Primitive, Solid, Vec, normal_quats
from shared.maps.splatmap import SplatMap

__all__ = ["DENSITY", "IN_PLANE_FACTOR", "NORMAL_FACTOR", "CLEARANCE", "KIND_GROUND", "KIND_OBJECT",
           "KIND_FLOATER", "Scene", "SceneBuilder", "antipodal_pairs"]

DENSITY = 300.0  # surface splats per m^2 in every big scene (spacing 1/sqrt(300) = 5.8 cm)
IN_PLANE_FACTOR = 0.6  # in-plane std-dev / spacing
NORMAL_FACTOR = 0.1  # normal std-dev / in-plane std-dev
CLEARANCE = 0.5  # start/goal points keep at least this far from every splat centre [m]

KIND_GROUND = 0  # ground and backdrop (walls of an arena): not counted as clutter
KIND_OBJECT = 1  # object surfaces
KIND_FLOATER = 2  # floaters (free-space splats that training leaves behind)


@dataclass(frozen=True, eq=False)
class Scene:
    name: str
    map: SplatMap
    world_min: np.ndarray  # [3] m
    world_max: np.ndarray  # [3] m
    fly_height: float  # z of free space where a robot travels [m]
    start_radius: float  # radius of the start/goal circle at fly_height [m]
    description: str
    kinds: np.ndarray | None = None  # [N] int8: KIND_GROUND, KIND_OBJECT or KIND_FLOATER
    start_arc: tuple[float, ...] = (0.0, TWO_PI)  # start angles on the circle (goals are antipodal)
    center: tuple[float, ...] = (0.0, 0.0)  # x, y of the circle's centre [m]
    spacing: float = 1.0 / math.sqrt(DENSITY)  # surface splat spacing [m]

    @cached_property
    def tree(self) -> cKDTree:
        """k-d tree of the splat centres (built on first use)."""
        return cKDTree(self.map.means.astype(np.float64))

    def clearance(self, points: np.ndarray) -> np.ndarray:
        """Distance [K] from each point [K, 3] to the nearest splat centre."""
        d, _ = self.tree.query(np.atleast_2d(np.asarray(points, dtype=np.float64)))
        return np.asarray(d, dtype=np.float64)


def _start_points(scene: Scene, theta: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    cx, cy = scene.center
    def at(a: np.ndarray) -> np.ndarray:  # a [K] -> [K, 3]
        return np.stack([cx + radius * np.cos(a), cy + radius * np.sin(a),
                         np.full_like(a, scene.fly_height)], axis=-1)
    return at(theta), at(theta + math.pi)


def antipodal_pairs(scene: Scene, n: int, seed: int = 0, clearance: float = CLEARANCE
                    ) -> tuple[np.ndarray, np.ndarray]:
    """n start/goal pairs (starts [n, 3], goals [n, 3]) at opposite ends of diameters of the
    scene's start circle (radius `start_radius`, height `fly_height`), their angles evenly
    spread over `start_arc` with a random offset. A pair whose start or goal is closer
    than `clearance` to a splat centre is nudged (angle first, then radius outwards);
    ValueError if no nudge within a few degrees and 1 m frees it."""
    if n < 1:
        raise ValueError(f"n: expected a positive number of pairs, got {n}")
    rng = np.random.default_rng(seed)
    lo, hi = scene.start_arc
    span = hi - lo
    theta = lo + (np.arange(n) + rng.uniform(0.0, 1.0)) * span / n
    step = min(math.radians(0.5), span / n / 8)
    nudges = sorted((k * step for k in range(-8, 9)), key=abs)
    radii = scene.start_radius + 0.1 * np.arange(11)
    starts, goals = np.empty((n, 3)), np.empty((n, 3))
    for i, th in enumerate(theta):
        for r in radii:
            cand = th + np.asarray(nudges)
            s, g = _start_points(scene, cand, float(r))
            ok = np.minimum(scene.clearance(s), scene.clearance(g)) >= clearance
            if ok.any():
                k = int(np.argmax(ok))
                starts[i], goals[i] = s[k], g[k]
                break
        else:
            raise ValueError(f"{scene.name}: no start/goal pair near angle {th:.3f} rad with "
                             f"clearance {clearance} m (start_radius {scene.start_radius} m)")
    return starts, goals


class SceneBuilder:
    """Collects primitives, samples oriented splats on them and assembles a `Scene`.

        b = SceneBuilder(seed=0)
        b.add(Disc((0, 0, 0), 3.0), rgb=(0.4, 0.45, 0.35), ground=True)
        b.add(Box((0, 0, 0.5), (1, 1, 1.1), bottom=False), rgb=(0.6, 0.6, 0.6))
        scene = b.build("mine", fly_height=1.0, description="a box")
    """

    def __init__(self, seed: int = 0, density: float = DENSITY) -> None:
        if not density > 0:
            raise ValueError(f"density: expected a positive number of splats per m^2, got {density}")
        self.rng = np.random.default_rng(seed)
        self.spacing = 1.0 / math.sqrt(density)
        self._items: list[tuple[Primitive, np.ndarray, int]] = []

    def add(self, primitive: Primitive, rgb: Vec = (0.5, 0.5, 0.5), *, ground: bool = False) -> SceneBuilder:
        self._items.append((primitive, np.asarray(rgb, dtype=np.float64),
                            KIND_GROUND if ground else KIND_OBJECT))
        return self

    def _surfaces(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        rng, spacing = self.rng, self.spacing
        pts_l: list[np.ndarray] = []
        nrm_l: list[np.ndarray] = []
        rgb_l: list[np.ndarray] = []
        kind_l: list[np.ndarray] = []
        for prim, colour, k in self._items:
            p, n = prim.sample(rng, spacing)
            pts_l.append(p)
            nrm_l.append(n)
            rgb_l.append(np.broadcast_to(colour, (len(p), 3)))
            kind_l.append(np.full(len(p), k, dtype=np.int8))
        pts, nrm = np.concatenate(pts_l), np.concatenate(nrm_l)
        rgb, kind = np.concatenate(rgb_l), np.concatenate(kind_l)
        # trained splats do not live underground or inside solids
        keep = (kind == KIND_GROUND) | (pts[:, 2] >= 0.0)
        tree = cKDTree(pts)
        for prim, _, _ in self._items:
            if not prim.solid:
                continue
            solid = cast(Solid, prim)
            idx = np.asarray(tree.query_ball_point(np.asarray(solid.center, dtype=np.float64),
                                                   solid.bounding_radius() + 1e-6), dtype=np.int64)
            if len(idx):
                keep[idx[solid.contains(pts[idx], 1e-3)]] = False
        return pts[keep], nrm[keep], rgb[keep], kind[keep]

    def build(self, name: str, *, fly_height: float, description: str,
              start_radius: float | None = None, start_arc: tuple[float, ...] = (0.0, TWO_PI),
              floater_fraction: float = 0.01, keep_out: np.ndarray | None = None,
              clearance: float = CLEARANCE) -> Scene:
        """Sample the surfaces, add floaters, choose the start circle and make the Scene.

        start_radius: None picks the smallest circle at fly_height that keeps
            clearance + 0.1 m from every object splat (so it lies outside the objects).
        keep_out: points [K, 3] floaters keep clearance + 0.1 m away from (a passage the
            robot must find clear); the start circle (its arc) is always kept clear.
        """
        rng, spacing = self.rng, self.spacing
        pts, nrm, rgb, kind = self._surfaces()
        n_surf = len(pts)
        margin = clearance + 0.1
        if start_radius is None:
            obj = pts[kind == KIND_OBJECT]
            dz = np.abs(obj[:, 2] - fly_height)
            near = dz < margin
            rho = np.hypot(obj[:, 0], obj[:, 1])
            if near.any():
                start_radius = float(np.max(rho[near] + np.sqrt(margin ** 2 - dz[near] ** 2)))
            else:
                start_radius = float(rho.max()) + margin if len(rho) else margin
            start_radius = math.ceil(start_radius * 10) / 10  # round up to 0.1 m

        # surface splats: flat along the normal, mostly opaque
        s1 = IN_PLANE_FACTOR * spacing * np.exp(rng.normal(0.0, 0.15, n_surf))
        s2 = IN_PLANE_FACTOR * spacing * np.exp(rng.normal(0.0, 0.15, n_surf))
        s3 = NORMAL_FACTOR * np.sqrt(s1 * s2) * np.exp(rng.normal(0.0, 0.1, n_surf))
        scales = np.stack([s1, s2, s3], axis=1)
        quats = normal_quats(nrm, rng)
        faint = rng.uniform(size=n_surf) < 0.1
        opac = np.where(faint, rng.uniform(0.3, 0.6, n_surf), rng.uniform(0.6, 1.0, n_surf))
        rgb = np.clip(rgb + rng.normal(0.0, 0.04, (n_surf, 3)), 0.02, 0.98)

        # floaters: small, isotropic, faint, in free space away from the start circle
        arc = np.linspace(start_arc[0], start_arc[1], max(16, int(abs(start_arc[1] - start_arc[0])
                                                                   * start_radius / 0.02)))
        ring = np.stack([start_radius * np.cos(arc), start_radius * np.sin(arc),
                         np.full_like(arc, fly_height)], axis=1)
        ring = np.concatenate([ring, ring * [-1, -1, 1]])
        avoid = ring if keep_out is None else np.concatenate([ring, np.asarray(keep_out, dtype=np.float64)])
        f_pts = self._floaters(int(round(floater_fraction * n_surf)), pts, avoid, margin)
        n_f = len(f_pts)
        f_scales = np.repeat(rng.uniform(0.005, 0.02, n_f)[:, None], 3, axis=1)
        f_q = rng.normal(size=(n_f, 4))
        f_q /= np.linalg.norm(f_q, axis=1, keepdims=True)
        f_opac = rng.uniform(0.05, 0.3, n_f)
        f_rgb = rng.uniform(0.3, 0.8, (n_f, 1)) * np.ones((1, 3))

        means = np.concatenate([pts, f_pts])
        splat_map = SplatMap.from_activated(
            means=means, quats=np.concatenate([quats, f_q]), scales=np.concatenate([scales, f_scales]),
            opacities=np.concatenate([opac, f_opac]), rgb=np.concatenate([rgb, f_rgb]))
        kinds = np.concatenate([kind, np.full(n_f, KIND_FLOATER, dtype=np.int8)])
        lo = np.minimum(means.min(axis=0), [-start_radius, -start_radius, 0.0])
        hi = np.maximum(means.max(axis=0), [start_radius, start_radius, fly_height])
        world_min = np.array([lo[0] - 0.5, lo[1] - 0.5, min(lo[2], 0.0)])
        world_max = np.array([hi[0] + 0.5, hi[1] + 0.5, hi[2] + 0.5])
        return Scene(name=name, map=splat_map, world_min=world_min, world_max=world_max,
                     fly_height=float(fly_height), start_radius=float(start_radius),
                     description=description, kinds=kinds, start_arc=tuple(map(float, start_arc)),
                     spacing=spacing)

    def _floaters(self, n: int, surface: np.ndarray, avoid: np.ndarray, margin: float) -> np.ndarray:
        if n == 0:
            return np.empty((0, 3))
        rng = self.rng
        lo, hi = surface.min(axis=0), surface.max(axis=0)
        hi = np.maximum(hi, lo + 0.5)
        t_surf, t_avoid = cKDTree(surface), cKDTree(avoid)
        found: list[np.ndarray] = []
        total = 0
        for _ in range(50):
            c = rng.uniform(lo, hi, (4 * n, 3))
            d_s, _ = t_surf.query(c, distance_upper_bound=0.2)
            d_a, _ = t_avoid.query(c, distance_upper_bound=margin)
            c = c[np.isinf(d_s) & np.isinf(d_a)]
            found.append(c)
            total += len(c)
            if total >= n:
                break
        return np.concatenate(found)[:n]
