"""Where "the map" comes from: `MapSource` (a named procedural scene or a 3DGS PLY, and the
transform into the world frame) and `load_map`, the one way a process loads it (moved into the
world frame and optionally opacity-filtered); the map store and the simulator both use them, so
they serve and collide with the same splats.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared.maps.splatmap import SplatMap, quat_to_rotmat

__all__ = ["MapSource", "load_map"]


@dataclass(frozen=True)
class MapSource:
    """Where a map comes from and how it is moved into the world frame.

    Exactly one of `scene` (a name of shared.maps.scenes.SCENE_NAMES, built with `scene_seed`)
    or `ply` (a 3DGS PLY path). x_world = scale * R x + translation, with R from
    `rotation`: 4 numbers (quaternion w, x, y, z; normalised here) or 9 numbers (a 3x3
    matrix, row-major). Splats with opacity below `min_opacity` are dropped (default 0:
    keep all; dropping splats removes obstacles, a safety decision).
    """

    scene: str | None = None
    ply: str | None = None
    scene_seed: int = 0
    scale: float = 1.0
    rotation: tuple[float, ...] | None = None
    translation: tuple[float, float, float] | None = None
    min_opacity: float = 0.0

    def __post_init__(self) -> None:
        if (self.scene is None) == (self.ply is None):
            raise ValueError("map source: give exactly one of scene or ply")
        if not (math.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"scale: expected a positive finite number, got {self.scale}")
        if self.rotation is not None:
            r = tuple(float(v) for v in self.rotation)
            if len(r) not in (4, 9) or not all(math.isfinite(v) for v in r):
                raise ValueError(f"rotation: expected 4 (quaternion w,x,y,z) or 9 (3x3 row-major) finite "
                                 f"numbers, got {list(self.rotation)}")
            object.__setattr__(self, "rotation", r)
            self.rotation_matrix()  # validates
        if self.translation is not None:
            t = tuple(float(v) for v in self.translation)
            if len(t) != 3 or not all(math.isfinite(v) for v in t):
                raise ValueError(f"translation: expected 3 finite numbers, got {list(self.translation)}")
            object.__setattr__(self, "translation", t)
        if not 0.0 <= self.min_opacity < 1.0:
            raise ValueError(f"min_opacity: expected a value in [0, 1), got {self.min_opacity}")

    def rotation_matrix(self) -> np.ndarray | None:
        if self.rotation is None:
            return None
        r = np.asarray(self.rotation, dtype=np.float64)
        if r.size == 4:
            norm = float(np.linalg.norm(r))
            if norm < 1e-12:
                raise ValueError("rotation: zero quaternion")
            rot: np.ndarray = quat_to_rotmat((r / norm)[None])[0]
            return rot
        R = r.reshape(3, 3)
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise ValueError("rotation: the 3x3 matrix is not a proper rotation")
        return R

    def describe(self) -> str:
        """A one-line description (reported as the map's `source`)."""
        what = f"scene:{self.scene}" + (f"@seed{self.scene_seed}" if self.scene_seed else "") \
            if self.scene is not None else f"ply:{self.ply}"
        parts = [what]
        if self.scale != 1.0:
            parts.append(f"scale={self.scale:g}")
        if self.rotation is not None:
            parts.append("rotation=" + ",".join(f"{v:g}" for v in self.rotation))
        if self.translation is not None:
            parts.append("translation=" + ",".join(f"{v:g}" for v in self.translation))
        if self.min_opacity:
            parts.append(f"min_opacity={self.min_opacity:g}")
        return " ".join(parts)


def load_map(source: MapSource) -> SplatMap:
    """Build or read the map of `source`, in the world frame."""
    R = source.rotation_matrix()
    t = None if source.translation is None else np.asarray(source.translation)
    # (imported here, not above: the PLY reader and the scenes (scipy.spatial) take ~0.5 s to import,
    # and only a process that loads the map needs them, not every one that parses a MapSource)
    from shared.maps.ply import read_ply
    from shared.maps.scenes import make_scene

    if source.ply is not None:
        return read_ply(source.ply, scale=source.scale, rotation=R, translation=t,
                        min_opacity=source.min_opacity)
    assert source.scene is not None  # __post_init__: exactly one of scene, ply
    m = make_scene(source.scene, seed=source.scene_seed).map
    if source.min_opacity:
        m = m.filter_opacity(source.min_opacity)
    if source.scale != 1.0 or R is not None or t is not None:
        m = m.transformed(scale=source.scale, rotation=R, translation=t)
    return m
