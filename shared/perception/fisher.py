"""Per-splat diagonal Fisher information of a rendered view (RGB + weighted depth).

F_i[theta] = sum_p ( sum_k (dC_pk / dtheta)^2 + lambda_D (dD_p / dtheta)^2 ),  theta a parameter of splat i,
i.e. diag(J^T J) with J the Jacobian of the rendered image (unit observation noise) and of the
composited depth D_p = sum_i w_pi tz_i weighted by lambda_D (`depth_weight`).

Closed form from the compositing weights (computed inside `shared.perception.render.rasterize`):
  dC_p/dalpha_pi = T_pi c_i - S_pi / (1 - alpha_pi),  S_pi = sum_{j behind i} w_pj c_j + T_p bg
  dD_p/dalpha_pi = T_pi tz_i - S^D_pi / (1 - alpha_pi),  and dD_p/dtz_i = w_pi
  dalpha/dmean2d = alpha Q d,  dalpha/dQ = -alpha/2 (dx^2, 2 dx dy, dy^2)  (zero where alpha is capped)
  dalpha/dlogit o = alpha (1 - o),  dC_pk/df_dc,ik = C0 w_pi  (0 where the colour is clipped)
and the per-(view, splat) Jacobian of (mean2d, conic, tz) w.r.t. (mu, log-scales) from
torch.func.jacfwd of the projection of one splat (smooth, local; not through the compositing).
Rotation is left out (as FisherRF does by default).

Groups (columns of the packed form): means [3], log_scales [3], opacity [1] (logit), color [3]
(SH DC coefficients f_dc, the stored parameter).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import cast

import numpy as np
import torch

from shared.maps.splatmap import SplatMap
from shared.perception.camera import Camera
from shared.perception.render import GROUPS, SplatTensors, as_splats, rasterize

DEFAULT_DEPTH_WEIGHT = 0.25  # (sigma_rgb / sigma_depth)^2 with sigma_rgb = 0.05, sigma_depth = 0.1 m


def unpack(packed: torch.Tensor) -> dict[str, torch.Tensor]:
    """[..., 10] -> {"means": [..., 3], "log_scales": [..., 3], "opacity": [..., 1], "color": [..., 3]}."""
    return {g: packed[..., s] for g, s in GROUPS.items()}


def pack(groups: dict[str, torch.Tensor]) -> torch.Tensor:
    return torch.cat([groups[g] for g in GROUPS], dim=-1)


def fisher_packed(cams: list[Camera], splats: SplatMap | SplatTensors,
                  ids: torch.Tensor | np.ndarray | Sequence[int] | None = None, *,  # [F]
                  depth_weight: float = DEFAULT_DEPTH_WEIGHT, bg: Sequence[float] | np.ndarray = (0.0, 0.0, 0.0),
                  restrict: bool = True, candidates: torch.Tensor | None = None,  # [C]
                  timings: dict[str, float] | None = None) -> torch.Tensor:
    """Diagonal Fisher of several views: [V, F, 10] for splats `ids` ([F] indices; None = all)."""
    S = as_splats(splats)
    if ids is None:
        ids = torch.arange(S.n)
    ids = torch.as_tensor(np.asarray(ids) if not torch.is_tensor(ids) else ids).long().reshape(-1)
    if len(ids) and (int(ids.min()) < 0 or int(ids.max()) >= S.n):
        raise ValueError(f"ids: expected indices in [0, {S.n}), got range [{int(ids.min())}, {int(ids.max())}]")
    if not depth_weight >= 0:
        raise ValueError(f"depth_weight: expected a non-negative number, got {depth_weight}")
    r = rasterize(list(cams), S, bg=bg, fisher_ids=ids, depth_weight=depth_weight, restrict=restrict,
                  candidates=candidates, timings=timings)
    return cast(torch.Tensor, r.fisher)  # fisher_ids given: set


def fisher_diag(camera: Camera, splats: SplatMap | SplatTensors,
                ids: torch.Tensor | np.ndarray | Sequence[int] | None = None, *,  # bool [N] or [F]
                depth_weight: float = DEFAULT_DEPTH_WEIGHT,
                bg: Sequence[float] | np.ndarray = (0.0, 0.0, 0.0)) -> dict[str, torch.Tensor]:
    """Diagonal Fisher of one view for splats `ids` (mask or indices; None = all), all splats occluding.

    Returns {"means": [F, 3], "log_scales": [F, 3], "opacity": [F, 1], "color": [F, 3]} (float64).
    """
    if ids is not None:
        a = np.asarray(ids.cpu() if torch.is_tensor(ids) else ids)
        ids = np.nonzero(a)[0] if a.dtype == bool else a
    return unpack(fisher_packed([camera], splats, ids, depth_weight=depth_weight, bg=bg)[0])
