"""The slow, plainly correct reference of the torch rasteriser (shared.perception.render).

`render_reference` is the model of render.py's docstring written out directly: a per-splat
projection and a per-pixel front-to-back loop in torch scalars (differentiable, for tiny images
only). The fast paths are held against it in the tests: `render.rasterize` (batched torch) and, through
it, shared.perception.fastraster.rasterize_fast (fused numba).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from shared.maps.splatmap import SH_C0
from shared.perception.camera import Camera
from shared.perception.render import ALPHA_MAX, ALPHA_MIN, DILATION, FOV_CLAMP, SIGMA_K, T_MIN, quat_to_rotmat


def render_reference(camera: Camera, means: torch.Tensor, quats: torch.Tensor, log_scales: torch.Tensor,
                     opacity_logits: torch.Tensor, sh_dc: torch.Tensor,
                     bg: Sequence[float] | np.ndarray = (0.0, 0.0, 0.0)
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-splat projection and per-pixel front-to-back loop, in torch scalars (differentiable).

    means [N, 3], quats [N, 4] (normalised here), log_scales [N, 3], opacity_logits [N], sh_dc [N, 3].
    Returns (rgb [H, W, 3], depth_sum [H, W], acc [H, W]). For tiny images only.
    """
    dt = means.dtype
    p = torch.as_tensor(camera.position, dtype=dt)
    Rwc = torch.as_tensor(camera.rotation, dtype=dt)
    limx, limy = (FOV_CLAMP * t for t in camera.tan_half_fov)
    proj = []
    for i in range(means.shape[0]):
        t = Rwc.T @ (means[i] - p)
        if not camera.near < float(t[2].detach()) < camera.far:
            continue
        o = torch.sigmoid(opacity_logits[i])
        if float(o.detach()) < ALPHA_MIN:
            continue
        txc = t[2] * torch.clamp(t[0] / t[2], -limx, limx)
        tyc = t[2] * torch.clamp(t[1] / t[2], -limy, limy)
        J = torch.zeros(2, 3, dtype=dt)
        J = torch.stack([torch.stack([camera.fx / t[2], torch.zeros((), dtype=dt), -camera.fx * txc / t[2] ** 2]),
                         torch.stack([torch.zeros((), dtype=dt), camera.fy / t[2], -camera.fy * tyc / t[2] ** 2])])
        q = quats[i] / torch.linalg.norm(quats[i])
        Rq = quat_to_rotmat(q)
        Sg = Rq @ torch.diag(torch.exp(2 * log_scales[i])) @ Rq.T
        cov = J @ Rwc.T @ Sg @ Rwc @ J.T + DILATION * torch.eye(2, dtype=dt)
        conic = torch.linalg.inv(cov)
        m = torch.stack([camera.fx * t[0] / t[2] + camera.cx, camera.fy * t[1] / t[2] + camera.cy])
        c = torch.clamp(0.5 + SH_C0 * sh_dc[i], 0.0, 1.0)
        proj.append((float(t[2].detach()), i, m, conic, o, c, t[2]))
    proj.sort(key=lambda e: (e[0], e[1]))
    bg_t = torch.as_tensor(np.asarray(bg, dtype=np.float64), dtype=dt)
    rows_rgb, rows_d, rows_a = [], [], []
    for r in range(camera.height):
        for col in range(camera.width):
            pix = torch.tensor([col + 0.5, r + 0.5], dtype=dt)
            T = torch.ones((), dtype=dt)
            C = torch.zeros(3, dtype=dt)
            D = torch.zeros((), dtype=dt)
            A = torch.zeros((), dtype=dt)
            for _, _, m, conic, o, c, z in proj:
                d = pix - m
                m2 = d @ conic @ d
                if float(m2.detach()) > SIGMA_K ** 2:
                    continue
                a = o * torch.exp(-0.5 * m2)
                if float(a.detach()) < ALPHA_MIN:
                    continue
                a = torch.clamp(a, max=ALPHA_MAX)
                if float((T * (1 - a)).detach()) < T_MIN:
                    break
                C = C + a * T * c
                D = D + a * T * z
                A = A + a * T
                T = T * (1 - a)
            rows_rgb.append(C + T * bg_t)
            rows_d.append(D)
            rows_a.append(A)
    H, W = camera.height, camera.width
    return (torch.stack(rows_rgb).reshape(H, W, 3), torch.stack(rows_d).reshape(H, W),
            torch.stack(rows_a).reshape(H, W))
