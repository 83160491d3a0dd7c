"""Procedural stand-ins for the paper's 3DGS scenes (Stonehenge, Statues, Flightgate,
Adirondacks), plus a tiny test scene and a narrow-gap scene.

The paper's maps are splatfacto checkpoints that are not available here, so these scenes
are built to look like trained maps to a safety barrier: splats lie ON surfaces, each one
flat along the surface normal (scale along the normal ~0.1 x the in-plane scale), with an
in-plane scale of ~0.6 x the local spacing and mostly high opacity (0.6-1.0), plus ~1%
floaters (small, isotropic, faint, in free space). Every big scene uses the same surface
density (`DENSITY` splats per m^2, spacing ~5.8 cm), so the local density a robot sees,
and with it the barrier's cost, is alike across scenes; the scene sizes and object counts
are chosen to reach the paper's splat counts.

World frame: metres, z up, ground plane z = 0, scenes centred on the origin in x, y.
Everything is deterministic given the seed (layout jitter, sampling, sizes, colours).

Build your own scene with `SceneBuilder` and the primitives `Rect`, `Disc`, `Box`,
`Cylinder`, `Ellipsoid` (spheres too) and `Torus`; see docs/scenes.md.
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, BinaryIO, Protocol, cast

import numpy as np
from scipy.spatial import cKDTree

from shared.maps.splatmap import SplatMap, quat_multiply

__all__ = [
    "DENSITY", "SCENE_NAMES", "TRAINED_SCENE_NAMES", "ALL_SCENE_NAMES", "KIND_GROUND", "KIND_OBJECT", "KIND_FLOATER",
    "Scene", "SceneBuilder", "make_scene", "antipodal_pairs",
    "Rect", "Disc", "Box", "Cylinder", "Ellipsoid", "Torus",
    "normal_quats", "rot_z", "rot_y", "load_donut", "donut_statistics", "overlap_statistics",
]

DENSITY = 300.0  # surface splats per m^2 in every big scene (spacing 1/sqrt(300) = 5.8 cm)
IN_PLANE_FACTOR = 0.6  # in-plane std-dev / spacing
NORMAL_FACTOR = 0.1  # normal std-dev / in-plane std-dev
CLEARANCE = 0.5  # start/goal points keep at least this far from every splat centre [m]

KIND_GROUND = 0  # ground and backdrop (walls of an arena): not counted as clutter
KIND_OBJECT = 1  # object surfaces
KIND_FLOATER = 2  # floaters (free-space splats that training leaves behind)

TWO_PI = 2.0 * math.pi

Vec = tuple[float, ...] | np.ndarray  # a point, size or colour [3] (or [2]), as a tuple or an array


# ----------------------------------------------------------------------------------------
# rotations
# ----------------------------------------------------------------------------------------
def rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_y(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_x(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def normal_quats(normals: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Unit quaternions (w, x, y, z) [N, 4] whose local z axis is `normals` [N, 3] (unit),
    with a uniformly random rotation about that axis (the in-plane orientation)."""
    n = np.asarray(normals, dtype=np.float64)
    # shortest arc e_z -> n: q = (1 + n_z, e_z x n) normalised; e_z x n = (-n_y, n_x, 0)
    q_arc = np.stack([1.0 + n[:, 2], -n[:, 1], n[:, 0], np.zeros(len(n))], axis=1)
    flip = q_arc[:, 0] < 1e-9  # n = -e_z: half turn about x
    q_arc[flip] = [0.0, 1.0, 0.0, 0.0]
    q_arc /= np.linalg.norm(q_arc, axis=1, keepdims=True)
    half = rng.uniform(0.0, math.pi, len(n))
    q_spin = np.stack([np.cos(half), np.zeros(len(n)), np.zeros(len(n)), np.sin(half)], axis=1)
    q = quat_multiply(q_arc, q_spin)
    return np.asarray(q / np.linalg.norm(q, axis=1, keepdims=True), dtype=np.float64)


class Primitive(Protocol):
    """What `SceneBuilder.add` takes: `sample(rng, spacing)` gives (points [n, 3], normals [n, 3]);
    a `solid` one is also a `Solid` (its inside is kept free of surface splats)."""
    solid: bool

    def sample(self, rng: np.random.Generator, spacing: float) -> tuple[np.ndarray, np.ndarray]: ...


class Solid(Primitive, Protocol):
    """A primitive with an inside: `contains(p [K, 3], margin)` [K] bool, within `bounding_radius()` of `center`."""
    @property
    def center(self) -> Vec: ...

    def contains(self, p: np.ndarray, margin: float) -> np.ndarray: ...

    def bounding_radius(self) -> float: ...


# ----------------------------------------------------------------------------------------
# primitives: each samples (points [n, 3], normals [n, 3]) at a given spacing
# ----------------------------------------------------------------------------------------
def _jittered_grid(rng: np.random.Generator, nu: int, nv: int) -> tuple[np.ndarray, np.ndarray]:
    """nu*nv points in [0, 1)^2, one per grid cell, jittered inside it (like trained splats:
    regular on average, irregular in detail)."""
    i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    u = (i.ravel() + rng.uniform(0.1, 0.9, i.size)) / nu
    v = (j.ravel() + rng.uniform(0.1, 0.9, j.size)) / nv
    return u, v


def _rings(rng: np.random.Generator, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ring sampling: ring k gets counts[k] points. Returns (t, s) in [0, 1): t across the
    rings (ring index + jitter) and s along each ring (slot + jitter)."""
    counts = np.asarray(counts, dtype=np.int64)
    k = np.repeat(np.arange(len(counts)), counts)
    start = np.repeat(np.cumsum(counts) - counts, counts)
    j = np.arange(len(k)) - start
    t = (k + rng.uniform(0.1, 0.9, len(k))) / len(counts)
    s = (j + rng.uniform(0.1, 0.9, len(k))) / counts[k]
    return t, s


def _place(center: Vec, R: np.ndarray, local_p: np.ndarray,  # center [3], R [3, 3], local_p [n, 3]
           local_n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # local_n [n, 3]
    R = np.asarray(R, dtype=np.float64)
    return local_p @ R.T + np.asarray(center, dtype=np.float64), local_n @ R.T


@dataclass(frozen=True)
class Rect:
    """A flat rectangle (not a solid): centre, size (u, v) in its plane, R (local z = normal)."""
    center: Vec
    size: tuple[float, ...]
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    solid = False

    def sample(self, rng: np.random.Generator, spacing: float) -> tuple[np.ndarray, np.ndarray]:
        w, h = self.size
        u, v = _jittered_grid(rng, max(1, round(w / spacing)), max(1, round(h / spacing)))
        p = np.stack([(u - 0.5) * w, (v - 0.5) * h, np.zeros_like(u)], axis=1)
        return _place(self.center, self.R, p, np.tile([0.0, 0.0, 1.0], (len(u), 1)))


@dataclass(frozen=True)
class Disc:
    """A flat disc (not a solid): centre, radius, R (local z = normal)."""
    center: Vec
    radius: float
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    solid = False

    def sample(self, rng: np.random.Generator, spacing: float) -> tuple[np.ndarray, np.ndarray]:
        n = max(1, round(2 * self.radius / spacing))
        u, v = _jittered_grid(rng, n, n)
        x, y = (u - 0.5) * 2 * self.radius, (v - 0.5) * 2 * self.radius
        keep = x * x + y * y <= self.radius ** 2
        p = np.stack([x[keep], y[keep], np.zeros(keep.sum())], axis=1)
        return _place(self.center, self.R, p, np.tile([0.0, 0.0, 1.0], (len(p), 1)))


@dataclass(frozen=True)
class Box:
    """A solid box: centre, size (full edge lengths in its local x, y, z), R. `bottom=False`
    leaves out the local -z face (a box standing on, or sunk into, the ground)."""
    center: Vec
    size: tuple[float, ...]
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    bottom: bool = True
    solid = True

    def sample(self, rng: np.random.Generator, spacing: float) -> tuple[np.ndarray, np.ndarray]:
        h = 0.5 * np.asarray(self.size, dtype=np.float64)
        ps, ns = [], []
        for a in range(3):
            b, c = (a + 1) % 3, (a + 2) % 3
            for sign in (-1.0, 1.0):
                if a == 2 and sign < 0 and not self.bottom:
                    continue
                u, v = _jittered_grid(rng, max(1, round(2 * h[b] / spacing)), max(1, round(2 * h[c] / spacing)))
                p = np.empty((len(u), 3))
                p[:, a], p[:, b], p[:, c] = sign * h[a], (2 * u - 1) * h[b], (2 * v - 1) * h[c]
                nrm = np.zeros((len(u), 3))
                nrm[:, a] = sign
                ps.append(p)
                ns.append(nrm)
        return _place(self.center, self.R, np.concatenate(ps), np.concatenate(ns))

    def contains(self, p: np.ndarray, margin: float) -> np.ndarray:  # p [K, 3] -> [K] bool
        local: np.ndarray = (p - np.asarray(self.center)) @ np.asarray(self.R)
        return np.asarray(np.all(np.abs(local) < 0.5 * np.asarray(self.size) - margin, axis=1), dtype=bool)

    def bounding_radius(self) -> float:
        return 0.5 * float(np.linalg.norm(self.size))


@dataclass(frozen=True)
class Cylinder:
    """A solid cylinder: centre (middle of the axis), radius, length, R (local z = axis);
    caps=(bottom, top) chooses which end discs get splats."""
    center: Vec
    radius: float
    length: float
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    caps: tuple[bool, bool] = (True, True)
    solid = True

    def sample(self, rng: np.random.Generator, spacing: float) -> tuple[np.ndarray, np.ndarray]:
        r, half = self.radius, 0.5 * self.length
        u, v = _jittered_grid(rng, max(3, round(TWO_PI * r / spacing)), max(1, round(self.length / spacing)))
        ang = TWO_PI * u
        ps = [np.stack([r * np.cos(ang), r * np.sin(ang), (2 * v - 1) * half], axis=1)]
        ns = [np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], axis=1)]
        for sign, on in zip((-1.0, 1.0), self.caps):
            if on:
                dp, dn = Disc((0.0, 0.0, 0.0), r).sample(rng, spacing)
                dp[:, 2] = sign * half
                dn[:, 2] = sign
                ps.append(dp)
                ns.append(dn)
        return _place(self.center, self.R, np.concatenate(ps), np.concatenate(ns))

    def contains(self, p: np.ndarray, margin: float) -> np.ndarray:  # p [K, 3] -> [K] bool
        local: np.ndarray = (p - np.asarray(self.center)) @ np.asarray(self.R)
        return np.asarray((np.hypot(local[:, 0], local[:, 1]) < self.radius - margin)
                          & (np.abs(local[:, 2]) < 0.5 * self.length - margin), dtype=bool)

    def bounding_radius(self) -> float:
        return math.hypot(self.radius, 0.5 * self.length)


@dataclass(frozen=True)
class Ellipsoid:
    """A solid ellipsoid (a sphere when the three radii are equal): centre, radii, R."""
    center: Vec
    radii: tuple[float, ...]
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    solid = True

    def area(self) -> float:  # Knud Thomsen's approximation (exact for a sphere)
        a, b, c = self.radii
        p = 1.6075
        return float(4 * math.pi * (((a * b) ** p + (a * c) ** p + (b * c) ** p) / 3) ** (1 / p))

    def sample(self, rng: np.random.Generator, spacing: float) -> tuple[np.ndarray, np.ndarray]:
        r_eff = math.sqrt(self.area() / (4 * math.pi))
        n_rings = max(2, round(math.pi * r_eff / spacing))
        theta_c = (np.arange(n_rings) + 0.5) * math.pi / n_rings
        counts = np.maximum(1, np.round(TWO_PI * r_eff * np.sin(theta_c) / spacing)).astype(int)
        t, s = _rings(rng, counts)
        theta, phi = math.pi * t, TWO_PI * s
        unit = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], axis=1)
        radii = np.asarray(self.radii, dtype=np.float64)
        nrm = unit / radii
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        return _place(self.center, self.R, unit * radii, nrm)

    def contains(self, p: np.ndarray, margin: float) -> np.ndarray:  # p [K, 3] -> [K] bool
        local: np.ndarray = (p - np.asarray(self.center)) @ np.asarray(self.R)
        return np.asarray(np.linalg.norm(local / np.asarray(self.radii), axis=1) < 1.0 - margin / min(self.radii),
                          dtype=bool)

    def bounding_radius(self) -> float:
        return float(max(self.radii))


@dataclass(frozen=True)
class Torus:
    """A solid torus (a ring): centre, major radius, minor (tube) radius, R (local z = axis)."""
    center: Vec
    major: float
    minor: float
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    solid = True

    def sample(self, rng: np.random.Generator, spacing: float) -> tuple[np.ndarray, np.ndarray]:
        big, small = self.major, self.minor
        n_v = max(3, round(TWO_PI * small / spacing))
        v_c = (np.arange(n_v) + 0.5) * TWO_PI / n_v
        counts = np.maximum(1, np.round(TWO_PI * (big + small * np.cos(v_c)) / spacing)).astype(int)
        t, s = _rings(rng, counts)
        v, u = TWO_PI * t, TWO_PI * s
        rho = big + small * np.cos(v)
        p = np.stack([rho * np.cos(u), rho * np.sin(u), small * np.sin(v)], axis=1)
        nrm = np.stack([np.cos(v) * np.cos(u), np.cos(v) * np.sin(u), np.sin(v)], axis=1)
        return _place(self.center, self.R, p, nrm)

    def contains(self, p: np.ndarray, margin: float) -> np.ndarray:  # p [K, 3] -> [K] bool
        local: np.ndarray = (p - np.asarray(self.center)) @ np.asarray(self.R)
        d = np.hypot(np.hypot(local[:, 0], local[:, 1]) - self.major, local[:, 2])
        return np.asarray(d < self.minor - margin, dtype=bool)

    def bounding_radius(self) -> float:
        return self.major + self.minor


# ----------------------------------------------------------------------------------------
# scene and builder
# ----------------------------------------------------------------------------------------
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


# ----------------------------------------------------------------------------------------
# the scenes
# ----------------------------------------------------------------------------------------
STONE = (0.55, 0.54, 0.5)
GRASS = (0.33, 0.42, 0.25)
BURY = 0.05  # objects standing on the ground are sunk this far into it [m]


def _scatter(rng: np.random.Generator, n: int, r_max: float, min_dist: float, r_min: float = 0.0,
             taken: list[np.ndarray] | None = None, tries: int = 20000) -> list[np.ndarray]:  # points [2] each
    """Up to n points in the annulus r_min..r_max, pairwise >= min_dist apart (dart throwing)."""
    pts: list[np.ndarray] = [] if taken is None else list(taken)
    out: list[np.ndarray] = []
    for _ in range(tries):
        if len(out) == n:
            break
        r = math.sqrt(rng.uniform(r_min ** 2, r_max ** 2))
        a = rng.uniform(0, TWO_PI)
        p = np.array([r * math.cos(a), r * math.sin(a)])
        if all(np.hypot(*(p - q)) >= min_dist for q in pts):
            pts.append(p)
            out.append(p)
    return out


def _standing_box(x: float, y: float, size: tuple[float, float, float], yaw: float, **kw: Any) -> Box:
    """A box standing on the ground (sunk BURY into it), size = (sx, sy, height above ground)."""
    sx, sy, h = size
    return Box((x, y, 0.5 * (h - BURY)), (sx, sy, h + BURY), rot_z(yaw), bottom=False, **kw)


def _stonehenge(seed: int = 0, *, ring_radius: float = 4.0, n_stones: int = 16, ground_radius: float = 7.2,
                n_trilithons: int = 3, density: float = DENSITY, fly_height: float = 1.0) -> Scene:
    rng = np.random.default_rng(seed)
    b = SceneBuilder(seed + 1, density)
    b.add(Disc((0.0, 0.0, 0.0), ground_radius), GRASS, ground=True)
    step = TWO_PI / n_stones
    top = 2.0
    for k in range(n_stones):
        a = k * step + rng.normal(0, 0.01)
        r = ring_radius + rng.normal(0, 0.04)
        size = (0.8 * rng.uniform(0.92, 1.08), 0.5 * rng.uniform(0.92, 1.08), top)
        b.add(_standing_box(r * math.cos(a), r * math.sin(a), size, a + math.pi / 2 + rng.normal(0, 0.04)),
              np.array(STONE) * rng.uniform(0.9, 1.1))
    missing = set(rng.choice(n_stones, size=n_stones // 6, replace=False).tolist())
    chord = 2 * ring_radius * math.sin(step / 2)
    for k in range(n_stones):  # lintels on top, sunk 3 cm into the stones
        if k in missing:
            continue
        a = (k + 0.5) * step
        r = ring_radius * math.cos(step / 2)
        b.add(Box((r * math.cos(a), r * math.sin(a), top + 0.17), (chord + 0.7, 0.5, 0.4),
                  rot_z(a + math.pi / 2)), np.array(STONE) * rng.uniform(0.9, 1.1))
    for k in range(n_trilithons):  # an inner horseshoe of taller trilithons
        a = math.pi / 2 + (k - (n_trilithons - 1) / 2) * 1.0 + rng.normal(0, 0.03)
        r, h = 2.0, 2.6
        tangent = np.array([-math.sin(a), math.cos(a)])
        centre = np.array([r * math.cos(a), r * math.sin(a)])
        for side in (-1, 1):
            x, y = centre + side * 0.55 * tangent
            b.add(_standing_box(x, y, (0.7, 0.6, h), a + math.pi / 2), np.array(STONE) * rng.uniform(0.9, 1.1))
        b.add(Box((centre[0], centre[1], h + 0.17), (2.2, 0.6, 0.4), rot_z(a + math.pi / 2)),
              np.array(STONE) * rng.uniform(0.9, 1.1))
    return b.build("stonehenge", fly_height=fly_height,
                   description=f"{n_stones} standing stones (0.8 x 0.5 x 2.0 m) in a ring of radius "
                               f"{ring_radius} m with lintels, {n_trilithons} inner trilithons, on a "
                               f"grass disc of radius {ground_radius} m")


def _statue(b: SceneBuilder, rng: np.random.Generator, x: float, y: float, s: float) -> None:
    """A statue-like figure of scale s on a plinth at (x, y)."""
    yaw = rng.uniform(0, TWO_PI)
    R = rot_z(yaw)
    marble = np.array((0.85, 0.84, 0.8)) * rng.uniform(0.9, 1.05)
    plinth_h = 0.6 * s
    b.add(_standing_box(x, y, (1.1 * s, 1.1 * s, plinth_h), yaw), (0.5, 0.48, 0.45))
    base = np.array([x, y, plinth_h])
    def at(lx: float, ly: float, z: float) -> np.ndarray:
        return np.asarray(base + R @ np.array([lx, ly, z]), dtype=np.float64)
    kind = rng.integers(3)
    if kind == 0:  # standing figure: legs, torso, arms, head
        for side in (-1, 1):
            b.add(Cylinder(at(0.14 * s * side, 0, 0.42 * s), 0.11 * s, 0.9 * s, R, caps=(False, False)), marble)
            b.add(Cylinder(at(0.36 * s * side, 0, 1.22 * s), 0.065 * s, 0.7 * s,
                           R @ rot_y(side * 0.25), caps=(True, True)), marble)
        b.add(Box(at(0, 0, 1.2 * s), (0.56 * s, 0.32 * s, 0.74 * s), R), marble)
        b.add(Ellipsoid(at(0, 0, 1.75 * s), (0.15 * s, 0.15 * s, 0.18 * s), R), marble)
    elif kind == 1:  # bust on a column
        b.add(Cylinder(at(0, 0, 0.6 * s), 0.18 * s, 1.2 * s, R, caps=(False, True)), marble)
        b.add(Ellipsoid(at(0, 0, 1.45 * s), (0.35 * s, 0.25 * s, 0.3 * s), R), marble)
        b.add(Ellipsoid(at(0, 0, 1.92 * s), (0.17 * s, 0.17 * s, 0.21 * s), R), marble)
    else:  # seated figure: block seat, torso, head, knees
        b.add(Box(at(0, -0.15 * s, 0.3 * s), (0.7 * s, 0.5 * s, 0.6 * s), R, bottom=False), marble)
        b.add(Box(at(0, 0.2 * s, 0.45 * s), (0.55 * s, 0.45 * s, 0.22 * s), R), marble)
        b.add(Box(at(0, -0.2 * s, 0.95 * s), (0.52 * s, 0.3 * s, 0.7 * s), R), marble)
        b.add(Ellipsoid(at(0, -0.2 * s, 1.5 * s), (0.15 * s, 0.15 * s, 0.18 * s), R), marble)


def _statues(seed: int = 0, *, n_statues: int = 14, field_radius: float = 7.0, ground_radius: float = 12.2,
             density: float = DENSITY, fly_height: float = 1.0) -> Scene:
    rng = np.random.default_rng(seed)
    b = SceneBuilder(seed + 1, density)
    b.add(Disc((0.0, 0.0, 0.0), ground_radius), (0.45, 0.43, 0.38), ground=True)
    spots = _scatter(rng, n_statues, field_radius, 2.6)
    for x, y in spots:
        _statue(b, rng, x, y, rng.uniform(1.3, 1.6))
    return b.build("statues", fly_height=fly_height,
                   description=f"{len(spots)} statue-like figures (2.5-4 m tall with plinths) scattered "
                               f"within {field_radius} m, on a paved disc of radius {ground_radius} m")


def _flightgate(seed: int = 0, *, n_gates: int = 10, n_rings: int = 8, n_pylons: int = 8, arena: float = 23.5,
                wall_height: float = 3.5, density: float = DENSITY, fly_height: float = 1.0) -> Scene:
    rng = np.random.default_rng(seed)
    b = SceneBuilder(seed + 1, density)
    half = arena / 2
    b.add(Rect((0.0, 0.0, 0.0), (arena, arena)), (0.3, 0.3, 0.32), ground=True)
    for k in range(4):  # arena walls (backdrop), facing inwards
        a = k * math.pi / 2
        R = rot_z(a) @ rot_y(-math.pi / 2)  # local z -> -x rotated by a: inward normal
        b.add(Rect((half * math.cos(a), half * math.sin(a), wall_height / 2), (wall_height, arena), R),
              (0.6, 0.62, 0.65), ground=True)
    orange, blue = (0.95, 0.45, 0.1), (0.15, 0.35, 0.85)
    for k in range(n_gates):  # square gates: 1.6 m opening, 0.2 m beams, standing on the ground
        a = k * TWO_PI / n_gates + rng.normal(0, 0.05)
        r = 4.5 + rng.normal(0, 0.3)
        x, y = r * math.cos(a), r * math.sin(a)
        yaw = a + rng.normal(0, 0.15)  # opening faces the centre: diameters pass through it
        R = rot_z(yaw)
        o, w = 0.8, 0.2

        def at(lx: float, z: float, x: float = x, y: float = y, R: np.ndarray = R) -> np.ndarray:
            return np.asarray(np.array([x, y, 0.0]) + R @ np.array([0.0, lx, z]), dtype=np.float64)

        for side in (-1, 1):
            b.add(Box(at(side * (o + w / 2), (2 * (o + w) - BURY) / 2 - 0.0), (w, w, 2 * (o + w) + BURY), R,
                      bottom=False), orange)
        b.add(Box(at(0, 2 * o + 1.5 * w), (w, 2 * (o + w), w), R), orange)
        b.add(Box(at(0, w / 2), (w, 2 * o, w), R), orange)
    for k in range(n_rings):  # vertical torus rings on short posts
        a = (k + 0.5) * TWO_PI / n_rings + rng.normal(0, 0.05)
        r = 2.0 + rng.normal(0, 0.2)
        x, y = r * math.cos(a), r * math.sin(a)
        major, minor, zc = 0.75, 0.08, 1.1
        R = rot_z(a + rng.normal(0, 0.2)) @ rot_y(math.pi / 2)  # axis horizontal
        b.add(Torus((x, y, zc), major, minor, R), blue)
        post_top = zc - major
        b.add(Cylinder((x, y, (post_top - BURY) / 2), 0.05, post_top + BURY, caps=(False, False)), (0.2, 0.2, 0.2))
    for k in range(n_pylons):  # tall pylons between gates
        a = (k + 0.25) * TWO_PI / n_pylons + rng.normal(0, 0.1)
        r = 6.8 + rng.normal(0, 0.3)
        h = rng.uniform(2.5, 3.2)
        b.add(Cylinder((r * math.cos(a), r * math.sin(a), (h - BURY) / 2), 0.15, h + BURY, caps=(False, True)),
              (0.9, 0.9, 0.2))
    return b.build("flightgate", fly_height=fly_height,
                   description=f"drone course: {n_gates} square gates (1.6 m opening), {n_rings} torus "
                               f"rings (0.75 m radius) on posts, {n_pylons} pylons, in a {arena} m "
                               f"square arena with {wall_height} m walls")


def _adirondacks(seed: int = 0, *, n_trees: int = 44, n_rocks: int = 25, n_logs: int = 14, n_bushes: int = 20,
                 forest_radius: float = 10.0, ground_radius: float = 12.5, density: float = DENSITY,
                 fly_height: float = 1.0) -> Scene:
    rng = np.random.default_rng(seed)
    b = SceneBuilder(seed + 1, density)
    b.add(Disc((0.0, 0.0, 0.0), ground_radius), (0.3, 0.27, 0.18), ground=True)
    bark, leaves, rock, wood = (0.35, 0.25, 0.17), (0.18, 0.38, 0.16), (0.5, 0.5, 0.48), (0.45, 0.33, 0.2)
    trees = _scatter(rng, n_trees, forest_radius, 2.2)
    for x, y in trees:
        r = rng.uniform(0.12, 0.3)
        h = rng.uniform(4.0, 7.5)
        b.add(Cylinder((x, y, (h - BURY) / 2), r, h + BURY, caps=(False, True)), np.array(bark) * rng.uniform(0.8, 1.2))
        rz = rng.uniform(1.0, 1.8)
        rxy = rng.uniform(0.9, 1.5)
        zc = max(h - 0.4 * rz, 2.4 + rz)  # canopy bottom stays above 2.4 m
        b.add(Ellipsoid((x, y, zc), (rxy, rxy * rng.uniform(0.85, 1.15), rz), rot_z(rng.uniform(0, TWO_PI))),
              np.array(leaves) * rng.uniform(0.8, 1.2))
    taken = list(trees)
    for x, y in _scatter(rng, n_rocks, forest_radius, 1.2, taken=taken):
        taken.append(np.array([x, y]))
        radii = (rng.uniform(0.3, 0.8), rng.uniform(0.3, 0.7), rng.uniform(0.2, 0.5))
        b.add(Ellipsoid((x, y, 0.5 * radii[2]), radii, rot_z(rng.uniform(0, TWO_PI))),
              np.array(rock) * rng.uniform(0.85, 1.15))
    for x, y in _scatter(rng, n_bushes, forest_radius, 1.2, taken=taken):
        taken.append(np.array([x, y]))
        r = rng.uniform(0.4, 0.7)
        b.add(Ellipsoid((x, y, 0.8 * r), (r, r, r * rng.uniform(0.9, 1.3))), np.array(leaves) * rng.uniform(0.7, 1.1))
    for x, y in _scatter(rng, n_logs, forest_radius - 1.0, 2.5, taken=taken):
        r, length = rng.uniform(0.12, 0.25), rng.uniform(2.0, 3.5)
        R = rot_z(rng.uniform(0, TWO_PI)) @ rot_y(math.pi / 2)
        b.add(Cylinder((x, y, r - 0.03), r, length, R), np.array(wood) * rng.uniform(0.8, 1.2))
    return b.build("adirondacks", fly_height=fly_height,
                   description=f"forest clutter within {forest_radius} m: {len(trees)} trees (trunks and "
                               f"ellipsoid canopies above 2.4 m), rocks, bushes and fallen logs on a "
                               f"ground disc of radius {ground_radius} m")


def _tiny(seed: int = 0, *, density: float = DENSITY, fly_height: float = 0.6) -> Scene:
    rng = np.random.default_rng(seed)
    b = SceneBuilder(seed + 1, density)
    b.add(Rect((0.0, 0.0, 0.0), (1.8, 1.8)), GRASS, ground=True)
    b.add(_standing_box(0.3, 0.2, (0.25, 0.25, 0.9), rng.uniform(0, 1)), (0.7, 0.3, 0.3))
    b.add(_standing_box(-0.3, 0.15, (0.3, 0.2, 0.7), rng.uniform(0, 1)), (0.3, 0.3, 0.7))
    b.add(Ellipsoid((0.05, -0.3, 0.27), (0.3, 0.3, 0.3)), (0.8, 0.8, 0.3))
    return b.build("tiny", fly_height=fly_height,
                   description="two boxes and a sphere on a 1.8 m ground patch (for tests)")


def _narrow_gap(seed: int = 0, *, gap: float = 0.5, wall_height: float = 2.0, wall_thickness: float = 0.2,
                wall_length: float = 2.5, ground_size: float = 6.0, start_distance: float = 2.0,
                density: float = DENSITY, fly_height: float = 0.6) -> Scene:
    if not gap > 0:
        raise ValueError(f"gap: expected a positive width [m], got {gap}")
    b = SceneBuilder(seed + 1, density)
    b.add(Rect((0.0, 0.0, 0.0), (ground_size, ground_size)), GRASS, ground=True)
    for side in (-1, 1):
        y = side * (gap / 2 + wall_length / 2)
        b.add(Box((0.0, y, (wall_height - BURY) / 2), (wall_thickness, wall_length, wall_height + BURY),
                  bottom=False), (0.7, 0.68, 0.62))
    x = np.linspace(-start_distance - 0.5, start_distance + 0.5, 200)
    passage = np.stack([x, np.zeros_like(x), np.full_like(x, fly_height)], axis=1)
    half_arc = 0.3
    return b.build("narrow_gap", fly_height=fly_height, start_radius=start_distance,
                   start_arc=(math.pi - half_arc, math.pi + half_arc), keep_out=passage,
                   description=f"two walls ({wall_height} m high, {wall_thickness} m thick, "
                               f"{wall_length} m long) along y at x = 0 leaving a {gap} m gap at y = 0; "
                               f"start at x < 0, goal at x > 0 (start angles within "
                               f"{half_arc} rad of the -x axis)")


def _side_gap(seed: int = 0, *, gap: float = 0.8, gap_y: float = 1.6, y_low: float = -2.4, y_high: float = 4.8,
              wall_height: float = 2.0, wall_thickness: float = 0.2, density: float = DENSITY,
              fly_height: float = 0.6) -> Scene:
    """A wall at x = 0 from y_low to y_high with a gap of width `gap` centred at y = gap_y, off to
    the side of the line from (-2, 0) to (2, 0) (benchmarks/case23.py, docs/case23.md)."""
    if not gap > 0 or not y_low < gap_y - gap / 2 < gap_y + gap / 2 < y_high:
        raise ValueError(f"gap, gap_y: expected a positive gap inside ({y_low}, {y_high}), got {gap}, {gap_y}")
    b = SceneBuilder(seed + 1, density)
    b.add(Rect((0.0, (y_low + y_high) / 2, 0.0), (6.0, y_high - y_low + 1.0)), GRASS, ground=True)
    for lo, hi in ((y_low, gap_y - gap / 2), (gap_y + gap / 2, y_high)):
        b.add(Box((0.0, (lo + hi) / 2, (wall_height - BURY) / 2), (wall_thickness, hi - lo, wall_height + BURY),
                  bottom=False), (0.7, 0.68, 0.62))
    x = np.linspace(-2.5, 2.5, 200)
    keep = np.concatenate([np.stack([x, np.zeros_like(x), np.full_like(x, fly_height)], axis=1),
                           np.stack([x, np.full_like(x, gap_y), np.full_like(x, fly_height)], axis=1)])
    return b.build("side_gap", fly_height=fly_height, start_radius=2.0, keep_out=keep,
                   description=f"a wall ({wall_height} m high) at x = 0 from y = {y_low} to {y_high} with a {gap} m "
                               f"gap at y = {gap_y}, off to the side of the way from (-2, 0) to (2, 0)")


def _pocket(seed: int = 0, *, density: float = DENSITY, fly_height: float = 0.6) -> Scene:
    b = SceneBuilder(seed + 1, density)
    b.add(Rect((0.0, 0.0, 0.0), (6.0, 6.0)), GRASS, ground=True)
    b.add(_standing_box(0.0, -0.3, (0.2, 1.4, 1.4), 0.0), (0.7, 0.68, 0.62))  # the wall, x = 0, y in [-1, 0.4]
    b.add(Box((0.9, 1.1, fly_height + 0.05), (1.1, 1.1, 1.0)), (0.6, 0.4, 0.3))  # closed on all six sides
    g = np.linspace(-0.3, 0.3, 4)
    inside = np.stack(np.meshgrid(0.9 + g, 1.1 + g, fly_height + 0.05 + g), axis=-1).reshape(-1, 3)
    return b.build("pocket", fly_height=fly_height, start_radius=2.6, keep_out=inside,  # no floater in the pocket
                   description="a 1.4 m wall across the way from (-2.6, 0) to (2.6, 0) and a closed 1.1 m box "
                               f"around (0.9, 1.1, {fly_height}) (an enclosed pocket, for planner tests)")


# ----------------------------------------------------------------------------------------
# trained-like stand-ins and the real donut (see docs/scenes.md, "Trained-like scenes")
# ----------------------------------------------------------------------------------------
DONUT_PLY = Path(__file__).resolve().parents[3] / "shared" / "data" / "donut_mip_splatting.ply"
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
    """The statistics the trained-like scenes are fitted to (docs/scenes.md): quantiles at
    TRAINED_P of log s_max, s_mid/s_max, s_min/s_mid and logit(opacity), the correlation of
    their normal scores, and overlap statistics of the centres."""
    from scipy.stats import norm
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
    from scipy.special import ndtr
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
                b.add(_standing_box(x, y, (rng.uniform(0.4, 1.2), rng.uniform(0.4, 1.2), rng.uniform(0.8, 2.5)),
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
    """The real Mip-Splatting donut (45,624 splats) scaled x20 and centred on the origin."""
    from shared.maps.ply import read_ply
    p = Path(path) if path is not None else DONUT_PLY
    if not p.exists():
        raise FileNotFoundError(f"the donut PLY is missing: {p} (the trained donut scenes need "
                                f"shared/data/donut_mip_splatting.ply beside the checkout)")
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


_BUILDERS: dict[str, Callable[..., Scene]] = {
    "stonehenge": _stonehenge, "statues": _statues, "flightgate": _flightgate,
    "adirondacks": _adirondacks, "tiny": _tiny, "narrow_gap": _narrow_gap, "pocket": _pocket,
}
SCENE_NAMES: tuple[str, ...] = tuple(_BUILDERS)  # the procedural stand-ins (as in the first results)


def _trained_builder(name: str, n: int) -> Callable[..., Scene]:
    def build(seed: int = 0, *, n_splats: int = n, density: float = TRAINED_DENSITY, offset: float = TRAINED_OFFSET,
              fly_height: float = 1.0) -> Scene:
        return _trained(seed, n_splats=n_splats, density=density, offset=offset, fly_height=fly_height, name=name)
    return build


_BUILDERS.update({name: _trained_builder(name, n) for name, n in TRAINED_SIZES.items()})
_BUILDERS.update({"donut": _donut, "donut_tiled": _donut_tiled})
# benchmark scenes (make_scene builds them; not in the registries above)
_BUILDERS.update({"side_gap": _side_gap})


def _deep_slot(seed: int = 0, *, gap: float = 0.8, depth: float = 1.6, density: float = DENSITY,
               fly_height: float = 0.6) -> Scene:
    """narrow_gap with walls `depth` thick: a slot whose inner faces run along the way through, seen
    edge-on by a camera facing the direction of travel (docs/case23.md, round 3)."""
    from dataclasses import replace  # (local: a minimal addition to this file)

    sc = _narrow_gap(seed, gap=gap, wall_thickness=depth, ground_size=7.0, start_distance=2.5, density=density,
                     fly_height=fly_height)
    return replace(sc, name="deep_slot", description=f"a {gap} m slot {depth} m deep through two walls "
                               f"(2 m high, 2.5 m long) at x in [-{depth / 2}, {depth / 2}]; start at x < 0")


_BUILDERS.update({"deep_slot": _deep_slot})


def _side_door(seed: int = 0, *, door: float = 0.8, door_x: float = 0.0, wall_y: float = 0.7,
               wall_thickness: float = 0.3, x_low: float = -3.6, x_high: float = 3.0, wall_height: float = 2.0,
               density: float = DENSITY, fly_height: float = 0.6) -> Scene:
    """A thick wall along x (y in [wall_y, wall_y + wall_thickness], x from x_low to x_high) with a door
    of width `door` centred at x = door_x, and an end wall closing the x < x_low side: a robot on the
    near side (y < wall_y) going round passes the door, whose near jamb (the end face before the door,
    facing +x) a camera along its travel never sees (docs/case23.md, round 4)."""
    if not door > 0 or not x_low < door_x - door / 2 < door_x + door / 2 < x_high:
        raise ValueError(f"door, door_x: expected a positive door inside ({x_low}, {x_high}), got {door}, {door_x}")
    b = SceneBuilder(seed + 1, density)
    b.add(Rect((-0.3, 0.3, 0.0), (8.0, 5.5)), GRASS, ground=True)
    y_c, z_c, z_size = wall_y + wall_thickness / 2, (wall_height - BURY) / 2, wall_height + BURY
    for lo, hi in ((x_low, door_x - door / 2), (door_x + door / 2, x_high)):
        b.add(Box(((lo + hi) / 2, y_c, z_c), (hi - lo, wall_thickness, z_size), bottom=False), (0.7, 0.68, 0.62))
    y_cap_low = -1.5
    b.add(Box((x_low - 0.1, (y_cap_low + wall_y + wall_thickness) / 2, z_c),
              (0.2, wall_y + wall_thickness - y_cap_low, z_size), bottom=False), (0.62, 0.6, 0.55))
    x = np.linspace(x_low + 0.3, x_high + 0.5, 200)
    y = np.linspace(-0.5, 2.6, 100)
    keep = np.concatenate([np.stack([x, np.zeros_like(x), np.full_like(x, fly_height)], axis=1),
                           np.stack([np.full_like(y, door_x), y, np.full_like(y, fly_height)], axis=1)])
    return b.build("side_door", fly_height=fly_height, start_radius=2.0, keep_out=keep,
                   description=f"a {wall_thickness} m thick wall ({wall_height} m high) along x from {x_low} to "
                               f"{x_high} at y = {wall_y} with a {door} m door at x = {door_x}, closed at "
                               f"x = {x_low}; the door is beside the way round the wall's far end")


_BUILDERS.update({"side_door": _side_door})
# trained-like stand-ins and the real donut (make_scene builds them too; the donut ones need the PLY)
TRAINED_SCENE_NAMES: tuple[str, ...] = tuple(TRAINED_SIZES) + ("donut", "donut_tiled")
ALL_SCENE_NAMES: tuple[str, ...] = SCENE_NAMES + TRAINED_SCENE_NAMES


def make_scene(name: str, seed: int = 0, **overrides: Any) -> Scene:
    """Build scene `name` (one of ALL_SCENE_NAMES) deterministically from `seed`. Keyword
    overrides change a scene's parameters, e.g. make_scene("narrow_gap", gap=0.6); every
    scene takes `density` (splats per m^2) and `fly_height`."""
    if name not in _BUILDERS:
        raise ValueError(f"unknown scene {name!r}; expected one of {', '.join(ALL_SCENE_NAMES)}")
    fn = _BUILDERS[name]
    allowed = [p for p in inspect.signature(fn).parameters if p != "seed"]
    unknown = sorted(set(overrides) - set(allowed))
    if unknown:
        raise ValueError(f"scene {name!r}: unknown parameter(s) {', '.join(unknown)}; "
                         f"expected some of {', '.join(allowed)}")
    n = overrides.get("n_splats", TRAINED_SIZES.get(name, 0))
    cache = scene_cache_dir()
    if cache is not None and isinstance(n, int) and n >= CACHE_MIN_SPLATS:
        return _cached_scene(cache, name, seed, overrides, lambda: fn(seed, **overrides))
    return fn(seed, **overrides)


# ---------------------------------------------------------------------------- the scene cache
SCENE_CACHE_ENV = "SPLATPILOT_SCENE_CACHE"
CACHE_MIN_SPLATS = 1_000_000  # trained-like scenes of this many splats or more are cached on disk


def scene_cache_dir() -> Path | None:
    """Where big generated scenes are kept: $SPLATPILOT_SCENE_CACHE ("off": no cache), else
    $XDG_CACHE_HOME/splatpilot/scenes (~/.cache/splatpilot/scenes)."""
    import os

    d = os.environ.get(SCENE_CACHE_ENV, "").strip()
    if d.lower() == "off":
        return None
    if d:
        return Path(d)
    base = os.environ.get("XDG_CACHE_HOME", "").strip() or str(Path.home() / ".cache")
    return Path(base) / "splatpilot" / "scenes"


def _generator_digest() -> str:
    """Digest of the code that generates scenes (this module and the map type): a change of
    the generator makes new cache entries, never a stale scene."""
    import hashlib

    from shared.maps import splatmap

    h = hashlib.sha256()
    for mod_file in (__file__, splatmap.__file__):
        h.update(Path(mod_file).read_bytes())
    return h.hexdigest()[:16]


def _cached_scene(cache: Path, name: str, seed: int, overrides: dict[str, Any], build: Callable[[], Scene]) -> Scene:
    """Scene `name` from the disk cache (its map memory-mapped read-only, shared between the
    processes that load it), generated and stored on a miss. One process generates, the others
    wait on a lock file; entries are written to a temporary name and renamed (a torn entry is
    never read; a garbled one is regenerated)."""
    import fcntl
    import hashlib
    import json

    from shared.maps.mapfile import MapFileError, open_mapfile, write_mapfile
    from shared.osutil import atomic_write

    key = hashlib.sha256(json.dumps([name, seed, sorted(overrides.items()), _generator_digest()],
                                    default=str).encode()).hexdigest()[:16]
    cache.mkdir(parents=True, exist_ok=True)
    meta_path = cache / f"{name}-s{seed}-{key}.json"

    def load() -> Scene | None:
        try:
            meta = json.loads(meta_path.read_text())
            _, m = open_mapfile(cache / meta["map_file"])
            kinds = np.load(cache / meta["kinds_file"], mmap_mode="r") if meta.get("kinds_file") else None
            return Scene(name=meta["name"], map=m, world_min=np.asarray(meta["world_min"]),
                         world_max=np.asarray(meta["world_max"]), fly_height=float(meta["fly_height"]),
                         start_radius=float(meta["start_radius"]), description=meta["description"],
                         kinds=kinds, start_arc=tuple(meta["start_arc"]), center=tuple(meta["center"]),
                         spacing=float(meta["spacing"]))
        except (OSError, ValueError, KeyError, TypeError, MapFileError):
            return None

    got = load()
    if got is not None:
        return got
    with open(cache / f"{name}-s{seed}-{key}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # another process may be generating it
        got = load()
        if got is not None:
            return got
        sc = build()
        vpath = write_mapfile(sc.map.with_pos_var(None), cache, 0)
        kinds_file = None
        if sc.kinds is not None:
            kinds_file = f"{name}-s{seed}-{key}.kinds.npy"
            kinds = np.ascontiguousarray(sc.kinds)
            atomic_write(cache / kinds_file, lambda f: np.save(f, kinds))
        meta = {"name": sc.name, "map_file": vpath.name, "kinds_file": kinds_file,
                "world_min": sc.world_min.tolist(), "world_max": sc.world_max.tolist(),
                "fly_height": sc.fly_height, "start_radius": sc.start_radius, "description": sc.description,
                "start_arc": list(sc.start_arc), "center": list(sc.center), "spacing": sc.spacing,
                "n_splats": len(sc.map), "generator": _generator_digest()}
        text = json.dumps(meta, indent=1).encode()

        def write_meta(f: BinaryIO) -> None:
            f.write(text)

        atomic_write(meta_path, write_meta)
        got = load()
        if got is None:
            raise RuntimeError(f"scene cache: {meta_path} was written but cannot be read back")
        return got
