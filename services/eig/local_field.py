"""The Fisher EIG field of a big map, held near the robot (the eig service's map holding).

`FisherPrior` on a whole map holds per splat, in memory of its own: the parameters as torch
tensors, the rasteriser's float64 constants (`FastSplats`) and the prior H [N, 10] in float64,
~300 bytes a splat: 2.9 GB for the eig service at 6M splats, beside the map file it maps.
A view, though, only ever renders the splats within its far plane and a little beside it,
so `LocalFisherField` holds those only:

- A *crop*: the splats that any camera within `reach_m` of a centre can render, with a
  `FisherPrior` over them (the parameters copied from the memory-mapped map file, the
  crop's rows only). A camera farther than `reach_m` from the centre (or with a longer reach
  than the crop was built for) moves the crop, centred ahead of the cameras along the way
  they moved (0.8 reach_m ahead: the next cut comes after ~1.8 reach_m of travel).
- The prior H of the splats outside the crop that a view has seen (a sparse store: ids and
  rows), carried into the next crop.

Exactness. A splat i is rendered by a camera at c only if the rasteriser keeps it: depth tz
in (near, far) and its 3-sigma screen box (SIGMA_K, DILATION, the FOV_CLAMP'd lateral
Jacobian: shared.perception.render and raster_kernels's `_cull_project`) meets the image. That
box bounds its lateral offset, |t_x| <= tz a_x + b_x s_i with a_x = (U_x + 3 sqrt(DILATION)) / f_x
(U_x the widest pixel distance from the principal point plus a pixel) and
b_x = SIGMA_K sqrt(1 + lim_x^2), so
    |mu_i - c| <= far sqrt(1 + a_x^2 + a_y^2) + s_i sqrt(b_x^2 + b_y^2)     (s_i: largest scale).
Every splat outside that ball of every camera of a call has no pixel and no Fisher: the crop
holds every splat within that bound plus `reach_m` of its centre, so images, Fisher terms,
EIG and H equal those of FisherPrior on the whole map (up to the order of float additions;
tests/services/test_eig_local_field.py holds them together). The masked splats outside the
crop add exact zeros.
"""

from __future__ import annotations

import ctypes
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from shared.maps.splatmap import SplatMap
from shared.perception.camera import Camera
from shared.perception.eig import FisherPrior, Mask, ViewModel, _as_ids, _lambda_row, default_lambdas
from shared.perception.fisher import DEFAULT_DEPTH_WEIGHT
from shared.perception.render import DILATION, FOV_CLAMP, SIGMA_K

_CHUNK = 1 << 18  # rows per pass over the mapped map when a crop is cut


def _trim_heap() -> None:
    """Hand freed heap back to the OS: glibc keeps the temporaries of a crop cut (~90 bytes a
    splat, 0.26 GB at 6M) otherwise."""
    try:
        ctypes.CDLL(None).malloc_trim(0)
    except (OSError, AttributeError):
        pass


def render_bound(cam: Camera) -> tuple[float, float]:
    """(r0, k): every splat the rasteriser can keep for `cam` has |mu - position| <= r0 + k s_max
    (module docstring), with a margin for rounding."""
    tx, ty = cam.tan_half_fov
    ux = max(cam.width - 0.5 - cam.cx, cam.cx - 0.5) + 1.0
    uy = max(cam.height - 0.5 - cam.cy, cam.cy - 0.5) + 1.0
    ax = (ux + SIGMA_K * math.sqrt(DILATION) + 1e-3) / cam.fx
    ay = (uy + SIGMA_K * math.sqrt(DILATION) + 1e-3) / cam.fy
    bx = SIGMA_K * math.sqrt(1.0 + (FOV_CLAMP * tx) ** 2)
    by = SIGMA_K * math.sqrt(1.0 + (FOV_CLAMP * ty) ** 2)
    r0 = cam.far * math.sqrt(1.0 + ax * ax + ay * ay)
    return r0 * (1 + 1e-6) + 1e-6, math.hypot(bx, by) * (1 + 1e-6)


class _Crop:
    def __init__(self, centre: np.ndarray, reach: float, r0: float, k: float, ids: np.ndarray,
                 field: FisherPrior) -> None:
        self.centre, self.reach, self.r0, self.k = centre, reach, r0, k
        self.ids = ids  # ascending splat ids of the map
        self.field = field

    def covers(self, cams: Sequence[Camera]) -> bool:
        for c in cams:
            r0, k = render_bound(c)
            if r0 > self.r0 or k > self.k or float(np.linalg.norm(c.position - self.centre)) > self.reach:
                return False
        return True

    def local(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(positions in `ids` of those in the crop, their crop-local indices)."""
        pos = np.searchsorted(self.ids, ids)
        pos_c = np.minimum(pos, max(len(self.ids) - 1, 0))
        hit = (pos < len(self.ids)) & (self.ids[pos_c] == ids) if len(self.ids) else np.zeros(len(ids), bool)
        return np.flatnonzero(hit), pos[hit]


class LocalFisherField(FisherPrior):
    """FisherPrior of a whole map (the same EIG, H and views), holding only a crop near the
    cameras (module docstring). A FisherPrior for its callers; `n` is the whole map's size and
    masks and ids are the whole map's."""

    def __init__(self, splat_map: SplatMap, *, view: ViewModel = ViewModel(), reach_m: float = 1.5,
                 lam: dict[str, float] | None = None, depth_weight: float = DEFAULT_DEPTH_WEIGHT,
                 bg: Sequence[float] | np.ndarray = (0.0, 0.0, 0.0), dtype: torch.dtype = torch.float32,
                 engine: str = "numba") -> None:
        if not (math.isfinite(reach_m) and reach_m > 0):
            raise ValueError(f"reach_m: expected a positive number, got {reach_m}")
        self.map = splat_map  # (memory maps of the host's map file: shared pages)
        self.view = view
        self.reach_m = float(reach_m)
        self.lam = default_lambdas() if lam is None else dict(lam)
        self.lam_row = _lambda_row(self.lam)
        self.depth_weight = float(depth_weight)
        self.bg = bg
        self.engine = engine
        self._dtype = dtype
        self.n_views = 0
        self.crops_cut = 0
        self._crop: _Crop | None = None
        self._store_ids = np.zeros(0, dtype=np.int64)  # seen splats outside the crop: their H rows
        self._store_h = np.zeros((0, 10))

    @property
    def n(self) -> int:
        return len(self.map)

    @property
    def n_held(self) -> int:
        """Splats the current crop holds (0 before the first view)."""
        return 0 if self._crop is None else len(self._crop.ids)

    # -- the crop -------------------------------------------------------------------------
    def _ids_near(self, centre: np.ndarray, radius: float, k: float) -> np.ndarray:
        """Splat ids with |mu - centre| <= radius + k s_max (a pass over the mapped columns)."""
        m = self.map
        out = []
        for s in range(0, len(m), _CHUNK):
            mu = np.asarray(m.means[s:s + _CHUNK], dtype=np.float64)
            smax = np.exp(np.asarray(m.log_scales[s:s + _CHUNK], dtype=np.float64).max(axis=1))
            d = np.sqrt(((mu - centre) ** 2).sum(axis=1))
            out.append(s + np.flatnonzero(d <= radius + k * smax))
        return np.concatenate(out) if out else np.zeros(0, dtype=np.int64)

    def _stash(self) -> None:
        """The current crop's seen H rows into the store (replacing the rows it had for them)."""
        crop = self._crop
        if crop is None:
            return
        H = crop.field.H.numpy()
        seen = np.flatnonzero((H != 0.0).any(axis=1))
        keep = ~np.isin(self._store_ids, crop.ids, assume_unique=True)
        ids = np.concatenate([self._store_ids[keep], crop.ids[seen]])
        rows = np.concatenate([self._store_h[keep], H[seen]])
        order = np.argsort(ids, kind="stable")
        self._store_ids, self._store_h = ids[order], np.ascontiguousarray(rows[order])

    def _cover(self, cams: Sequence[Camera]) -> _Crop:
        if self._crop is not None and self._crop.covers(cams):
            return self._crop
        P = np.array([c.position for c in cams], dtype=np.float64).reshape(-1, 3)
        centre = P.mean(axis=0)
        spread = float(np.linalg.norm(P - centre, axis=1).max())
        reach = max(self.reach_m, spread * (1 + 1e-9))
        if self._crop is not None:  # moving on: centre the new crop ahead, so it lasts twice as far
            step = centre - self._crop.centre
            d = float(np.linalg.norm(step))
            if d > 0:
                centre = centre + step / d * (0.8 * max(0.0, reach - spread))
        bounds = [render_bound(c) for c in cams] + [render_bound(self.view.camera(centre, 0.0))]
        r0, k = max(b[0] for b in bounds), max(b[1] for b in bounds)
        ids = self._ids_near(centre, r0 + reach, k)
        old = self._crop
        if old is not None and len(old.ids) == len(ids) and np.array_equal(old.ids, ids):
            self._crop = _Crop(centre, reach, r0, k, ids, old.field)
            return self._crop
        self._stash()
        self._crop = None
        del old  # the old crop's arrays go before the new ones are made
        m = self.map
        sub = SplatMap(means=m.means[ids], quats=m.quats[ids], log_scales=m.log_scales[ids],
                       opacity_logits=m.opacity_logits[ids], sh_dc=m.sh_dc[ids])
        field = FisherPrior(sub, view=self.view, lam=self.lam, depth_weight=self.depth_weight, bg=self.bg,
                            dtype=self._dtype, engine=self.engine, keep_splats=self.engine != "numba")
        del sub
        if len(self._store_ids) and len(ids):
            at, loc = _Crop(centre, reach, r0, k, self._store_ids, field).local(ids)  # ids found in the store
            field.H[torch.as_tensor(at)] = torch.as_tensor(self._store_h[loc])
        self._crop = _Crop(centre, reach, r0, k, ids, field)
        self.crops_cut += 1
        _trim_heap()
        return self._crop

    # -- FisherPrior's interface, on the whole map's ids ------------------------------------
    def prior(self, ids: np.ndarray) -> np.ndarray:
        """H_prior rows [len(ids), 10] of the splats `ids` (zero for those no view has seen)."""
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        out = np.zeros((len(ids), 10))
        if len(self._store_ids):
            pos = np.searchsorted(self._store_ids, ids)
            pos_c = np.minimum(pos, len(self._store_ids) - 1)
            hit = (pos < len(self._store_ids)) & (self._store_ids[pos_c] == ids)
            out[hit] = self._store_h[pos_c[hit]]
        if self._crop is not None:
            at, loc = self._crop.local(ids)
            out[at] = self._crop.field.H.numpy()[loc]
        return out

    def fisher(self, cams: list[Camera], ids: np.ndarray, timings: dict[str, float] | None = None,
               restrict: bool = True) -> torch.Tensor:
        """[V, len(ids), 10] Fisher of the splats `ids` in each camera (zero for those outside the crop:
        no camera of the call renders them)."""
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        crop = self._cover(cams)
        at, loc = crop.local(ids)
        out = torch.zeros((len(cams), len(ids), 10), dtype=torch.float64)
        if len(loc):
            out[:, torch.as_tensor(at)] = crop.field.fisher(cams, loc, timings, restrict).to(torch.float64)
        return out

    def add_view(self, camera: Camera, mask: Mask = None) -> None:
        """H_prior += F(camera) for the splats in `mask` (None: all)."""
        crop = self._cover([camera])
        if mask is None:
            crop.field.add_view(camera)
        else:
            _, loc = crop.local(_as_ids(mask, self.n))
            crop.field.add_view(camera, loc)
        self.n_views += 1
        _trim_heap()  # a view of the whole crop allocates ~70 bytes a splat of temporaries

    def eig_of_cameras(self, cams: list[Camera], mask: Mask = None, timings: dict[str, float] | None = None,
                       per_group: bool = False) -> Any:
        """EIG [V] of each camera (and, with per_group, {group: [V]}), over the masked splats."""
        ids = _as_ids(mask, self.n)
        crop = self._cover(cams)
        _, loc = crop.local(ids)
        return crop.field.eig_of_cameras(cams, loc, timings, per_group)
