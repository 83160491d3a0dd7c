"""Primitives of the procedural scenes: shapes that sample oriented surface points.

Each primitive's `sample(rng, spacing)` gives (points [n, 3], normals [n, 3]) on its surface at
about `spacing` apart; a solid one (`Box`, `Cylinder`, `Ellipsoid`, `Torus`) also says which
points lie inside it, so shared.maps.scenes.builder keeps its inside free of surface splats.
Also here: the rotations the scenes place them with, `normal_quats` (a splat lying flat on a
surface), and the ground helpers every scene uses (`standing_box`, `BURY`, the palette).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from shared.maps.splatmap import quat_multiply

__all__ = ["TWO_PI", "Vec", "Primitive", "Solid", "Rect", "Disc", "Box", "Cylinder", "Ellipsoid", "Torus",
           "rot_x", "rot_y", "rot_z", "normal_quats", "standing_box", "BURY", "STONE", "GRASS"]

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
# on the ground
# ----------------------------------------------------------------------------------------
STONE = (0.55, 0.54, 0.5)
GRASS = (0.33, 0.42, 0.25)
BURY = 0.05  # objects standing on the ground are sunk this far into it [m]


def standing_box(x: float, y: float, size: tuple[float, float, float], yaw: float, **kw: Any) -> Box:
    """A box standing on the ground (sunk BURY into it), size = (sx, sy, height above ground)."""
    sx, sy, h = size
    return Box((x, y, 0.5 * (h - BURY)), (sx, sy, h + BURY), rot_z(yaw), bottom=False, **kw)
