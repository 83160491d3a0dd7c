"""Pinhole camera in the OpenCV convention (x right, y down, z forward), world z up.

`rotation` is world_from_cam: its columns are the camera's x, y, z axes written in the
world frame, so a world point X has camera coordinates  X_c = rotation^T (X - position).
Pixel (col j, row i) has its centre at image coordinates (j + 0.5, i + 0.5); a camera
point projects to  u = fx X_c/Z_c + cx,  v = fy Y_c/Z_c + cy.  With cx = W/2, cy = H/2
the optical axis passes through the image centre.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Camera:
    position: np.ndarray  # [3] float64, world [m]
    rotation: np.ndarray  # [3, 3] float64, world_from_cam
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    near: float = 0.05
    far: float = 20.0

    def __post_init__(self) -> None:
        p = np.asarray(self.position, dtype=np.float64).reshape(-1)
        if p.shape != (3,) or not np.isfinite(p).all():
            raise ValueError(f"position: expected 3 finite numbers, got {np.asarray(self.position).tolist()}")
        R = np.asarray(self.rotation, dtype=np.float64)
        if R.shape != (3, 3) or not np.allclose(R.T @ R, np.eye(3), atol=1e-9) or np.linalg.det(R) < 0:
            raise ValueError("rotation: expected a 3x3 proper rotation matrix (world_from_cam)")
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"fx, fy: expected positive focal lengths, got {self.fx}, {self.fy}")
        if int(self.width) < 1 or int(self.height) < 1:
            raise ValueError(f"width, height: expected positive sizes, got {self.width}x{self.height}")
        if not 0 < self.near < self.far:
            raise ValueError(f"near, far: expected 0 < near < far, got {self.near}, {self.far}")
        object.__setattr__(self, "position", p)
        object.__setattr__(self, "rotation", R)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    # ----- construction ------------------------------------------------------------
    @staticmethod
    def looking(position: np.ndarray, heading: np.ndarray | float, width: int = 64, height: int = 48,
                fov_x_deg: float = 60.0, pitch: float = 0.0, near: float = 0.05,
                far: float = 20.0) -> Camera:
        """A camera at `position` whose optical axis is `heading`.

        heading: a yaw angle [rad] about world z (0 = +x), or a 3-vector direction (its
        horizontal part gives the yaw; its elevation is added to `pitch`). pitch > 0 looks up.
        Square pixels: fy = fx = (W/2) / tan(fov_x/2).
        """
        h = np.asarray(heading, dtype=np.float64)
        if h.ndim == 0:
            yaw = float(h)
        else:
            h = h.reshape(-1)
            if h.shape != (3,) or not np.isfinite(h).all() or np.linalg.norm(h) < 1e-12:
                raise ValueError(f"heading: expected a yaw or a non-zero 3-vector, got {h.tolist()}")
            yaw = math.atan2(h[1], h[0])
            pitch = pitch + math.atan2(h[2], math.hypot(h[0], h[1]))
        if not 0.0 < fov_x_deg < 179.0:
            raise ValueError(f"fov_x_deg: expected a value in (0, 179), got {fov_x_deg}")
        if abs(pitch) >= math.pi / 2 - 1e-6:
            raise ValueError(f"pitch: expected |pitch| < pi/2, got {pitch}")
        cp, sp = math.cos(pitch), math.sin(pitch)
        fwd = np.array([math.cos(yaw) * cp, math.sin(yaw) * cp, sp])
        right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])  # fwd x up, normalised
        down = np.cross(fwd, right)
        R = np.stack([right, down, fwd], axis=1)
        f = 0.5 * width / math.tan(math.radians(fov_x_deg) / 2)
        return Camera(position=np.asarray(position, dtype=np.float64), rotation=R, fx=f, fy=f,
                      cx=0.5 * width, cy=0.5 * height, width=width, height=height, near=near, far=far)

    # ----- geometry ----------------------------------------------------------------
    @property
    def forward(self) -> np.ndarray:  # [3] optical axis in the world
        return self.rotation[:, 2]

    @property
    def yaw(self) -> float:
        f = self.forward
        return math.atan2(f[1], f[0])

    @property
    def tan_half_fov(self) -> tuple[float, float]:
        return 0.5 * self.width / self.fx, 0.5 * self.height / self.fy

    def world_to_cam(self, points: np.ndarray) -> np.ndarray:
        """points [N, 3] world -> [N, 3] camera coordinates."""
        return np.asarray((np.asarray(points, dtype=np.float64) - self.position) @ self.rotation, dtype=np.float64)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """points [N, 3] world -> (uv [N, 2] image coordinates, z [N] depth)."""
        pc = self.world_to_cam(points)
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.stack([self.fx * pc[:, 0] / z + self.cx, self.fy * pc[:, 1] / z + self.cy], axis=1)
        return uv, z
