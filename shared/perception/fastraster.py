"""Fused numba rasteriser + diagonal Fisher: the CPU fast path under `FisherPrior`.

Same model as `shared.perception.render.rasterize` (its docstring has the equations; tests hold the
two together, and `rasterize` is itself held against shared.perception.render_reference and autograd).
Everything here is float64. One view at a time, four loops (the kernels of loops 1 and 3 are in
shared.perception.raster_kernels, those of loop 4 in shared.perception.fisher_kernels):

  1. culling + projection (`_cull_project`): the conservative box from the largest scale,
     then the exact EWA box, against the pixel rect of the asked splats (restrict=True)
     or the image; one pass over the candidate splats, no intermediates per (view, splat).
  2. depth order: a stable sort of the surviving entries by tz (ties by splat index).
  3. forward compositing (`_composite`) in depth order over each entry's box, with the
     per-pixel state (log T, C, Dsum, stopped): since entries are visited front to back,
     each pixel sees its splats in order without enumerating or sorting (pixel, splat)
     pairs. T is kept as a running product and the stop rule is the reference's
     T (1 - alpha) < 1e-4 (rasterize sums log(1 - alpha); the two agree to rounding).
  4. the Fisher pass (`_fisher_pass`): the same order again, re-deriving T and the
     inclusive sums, so S_pi = C_p - sum_{j<=i} w_pj c_j is known; for the asked splats'
     pairs it accumulates, per (view, splat) entry, the 6x6 matrix
         M = sum_p [ A2 e1 e1^T + lambda_D e2 e2^T ],  e1 = (G, 0),  e2 = (A_D G, w)
     with G = d alpha / d(u, v, Qa, Qb, Qc), A2 = |dC/dalpha|^2 (RGB), A_D = dD/dalpha,
     and the scalar opacity and colour sums. With J = d(u, v, Qa, Qb, Qc, tz)/d(mu, log s)
     (analytic, `_proj_jac`, once per entry) the geometric Fisher is
         F_theta = J[:, theta]^T M J[:, theta]
     which is exactly sum_p [A2 (G.J_theta)^2 + lambda_D (A_D G.J_theta + w dtz/dtheta)^2],
     the per-pair form `rasterize` uses.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from shared.maps.splatmap import SH_C0, SplatMap
from shared.perception.camera import Camera
from shared.perception.fisher_kernels import _assemble, _fisher_pass, _fisher_replay
from shared.perception.raster_kernels import _composite, _composite_rec, _cull_project, _masked_rect, _touched
from shared.perception.render import FOV_CLAMP, RasterResult, SplatTensors, as_splats, quat_to_rotmat

MAX_RECORDED_PAIRS = 2_000_000  # per view: 56 B each (index + 6 float64), ~112 MB at most


@dataclass(eq=False)
class FastSplats:
    """Per-splat constants of a map in numpy arrays, float64 (color_live a uint8 mask), built once per map."""

    means: np.ndarray  # [N, 3]
    rs: np.ndarray  # [N, 3, 3] R S (rotation times scales, column j scaled by s_j)
    opacity: np.ndarray  # [N] sigmoid(logit)
    rgb: np.ndarray  # [N, 3] clip(0.5 + C0 f_dc, 0, 1)
    color_live: np.ndarray  # [N, 3] uint8: 1 where the colour is not clipped (its derivative is C0 w), else 0
    smax: np.ndarray  # [N] largest scale

    @property
    def n(self) -> int:
        return len(self.means)

    @staticmethod
    def from_splats(splats: SplatMap | SplatTensors) -> FastSplats:
        S = as_splats(splats)
        d: Callable[[torch.Tensor], torch.Tensor] = lambda t: t.detach().to(torch.float64).cpu()  # noqa: E731
        ls = d(S.log_scales)
        rs = quat_to_rotmat(d(S.quats)) * torch.exp(ls)[:, None, :]
        raw = 0.5 + SH_C0 * d(S.sh_dc)
        c: Callable[[torch.Tensor], np.ndarray] = lambda t: np.ascontiguousarray(t.numpy(), dtype=np.float64)  # noqa: E731
        return FastSplats(means=c(d(S.means)), rs=c(rs), opacity=c(torch.sigmoid(d(S.opacity_logits))),
                          rgb=c(raw.clamp(0.0, 1.0)),
                          color_live=np.ascontiguousarray(((raw > 0) & (raw < 1)).numpy(), dtype=np.uint8),
                          smax=c(torch.exp(ls.max(1).values)))


def _sorted_unique(ids: object) -> np.ndarray:
    """ids as sorted unique int64 indices; an already sorted unique array (arange, a mask's
    nonzero) is passed through after an O(N) check instead of np.unique's O(N log N) sort
    (3.4 s per batch at 6M splats)."""
    a = np.asarray(ids.cpu() if torch.is_tensor(ids) else ids, dtype=np.int64).reshape(-1)
    if a.size < 2 or bool(np.all(a[1:] > a[:-1])):
        return a
    return np.unique(a)



# ---------------------------------------------------------------------------------------
# the public face
# ---------------------------------------------------------------------------------------
def _intrinsics(cam: Camera) -> np.ndarray:
    tx, ty = cam.tan_half_fov
    return np.array([cam.fx, cam.fy, cam.cx, cam.cy, FOV_CLAMP * tx, FOV_CLAMP * ty])


def rasterize_fast(cams: list[Camera], splats: SplatMap | SplatTensors | FastSplats, *,
                   bg: Sequence[float] | np.ndarray = (0.0, 0.0, 0.0),
                   fisher_ids: torch.Tensor | np.ndarray | Sequence[int] | None = None,  # [F]
                   depth_weight: float = 0.0, restrict: bool = False,
                   candidates: torch.Tensor | np.ndarray | Sequence[int] | None = None,  # [C]
                   timings: dict[str, float] | None = None, replay: bool = True) -> RasterResult:
    """`shared.perception.render.rasterize` (without `keep_pairs`) on the fused numba kernels.

    replay (default): the compositing pass records the asked entries' pairs and the Fisher is summed
    from the record (`_fisher_replay`); False, or more than MAX_RECORDED_PAIRS possible pairs in a
    view: the second front-to-back pass (`_fisher_pass`). Both give the same sums (tested).

    fisher_ids: [F] splat indices (None: images only). Returns a RasterResult with pairs=None;
    images are valid only on the asked splats' pixels when `restricted`.
    """
    fs = splats if isinstance(splats, FastSplats) else FastSplats.from_splats(splats)
    if not cams:
        raise ValueError("cams: expected at least one camera")
    H, W = cams[0].height, cams[0].width
    if any(c.height != H or c.width != W for c in cams):
        raise ValueError("cams: all cameras of one batch must have the same image size")
    if not depth_weight >= 0:
        raise ValueError(f"depth_weight: expected a non-negative number, got {depth_weight}")
    V, P, N = len(cams), H * W, fs.n
    tm: dict[str, float] = {} if timings is None else timings
    bg_a = np.asarray(bg, dtype=np.float64).reshape(3)
    sel = np.arange(N, dtype=np.int64) if candidates is None else _sorted_unique(candidates)
    lut = np.full(N, -1, dtype=np.int64)
    fid: np.ndarray | None = None
    if fisher_ids is not None:
        fid = np.asarray(fisher_ids.cpu() if torch.is_tensor(fisher_ids) else fisher_ids, dtype=np.int64).reshape(-1)
        if len(fid) and (fid.min() < 0 or fid.max() >= N):
            raise ValueError(f"fisher_ids: expected indices in [0, {N}), got range [{fid.min()}, {fid.max()}]")
        lut[fid] = np.arange(len(fid))
    restricted = bool(restrict and fid is not None)
    fsel = _sorted_unique(fid) if restricted and fid is not None else sel  # once, not per view
    fisher = np.zeros((V, 0 if fid is None else len(fid), 10))
    imgs = np.zeros((V, P, 5))
    Tfin = np.ones((V, P))
    n_visible: list[int] = []
    ef = np.empty((len(sel), 6))
    ei = np.empty((len(sel), 5), dtype=np.int64)
    full = np.array([0, W - 1, 0, H - 1], dtype=np.int64)
    for vi, cam in enumerate(cams):
        t0 = time.perf_counter()
        pos, R, intr = cam.position, cam.rotation, _intrinsics(cam)
        rect = full
        if restricted:
            n_f = _cull_project(fs.means, fs.rs, fs.opacity, fs.smax, fsel, pos, R, intr, cam.near, cam.far, full,
                                ef, ei)
            rect = np.empty(4, dtype=np.int64)
            if not _masked_rect(ef, ei, n_f, lut, W, H, rect):
                n_visible.append(0)
                tm["culling"] = tm.get("culling", 0.0) + time.perf_counter() - t0
                continue
        n = _cull_project(fs.means, fs.rs, fs.opacity, fs.smax, sel, pos, R, intr, cam.near, cam.far, rect, ef, ei)
        n_visible.append(int(n))
        order = np.argsort(ef[:n, 5], kind="stable")
        t1 = time.perf_counter()
        tm["culling"] = tm.get("culling", 0.0) + t1 - t0
        touched = np.zeros(P, dtype=np.bool_)
        if restricted:
            _touched(ef, ei, n, lut, fs.opacity, W, touched)
        t2 = time.perf_counter()
        tm["pairs"] = tm.get("pairs", 0.0) + t2 - t1
        stopped = np.zeros(P, dtype=np.bool_)
        ents = np.zeros(0, dtype=np.int64)
        rec: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None
        if fid is not None and len(fid):
            ents = np.nonzero(lut[ei[:n, 0]] >= 0)[0]
        if len(ents):
            mk = np.full(n, -1, dtype=np.int64)
            mk[ents] = np.arange(len(ents))
            # pairs of the asked entries are at most their boxes' pixels (and at most P each)
            bound = int(np.minimum((ei[ents, 2] - ei[ents, 1] + 1) * (ei[ents, 4] - ei[ents, 3] + 1), P).sum())
            if replay and bound <= MAX_RECORDED_PAIRS:
                rec = (np.empty(bound, dtype=np.int64), np.empty((bound, 6)), np.zeros(len(ents), dtype=np.int64),
                       np.zeros(len(ents), dtype=np.int64))
                _composite_rec(ef, ei, order, fs.opacity, fs.rgb, W, restricted, touched, imgs[vi], Tfin[vi], stopped,
                               mk, *rec)
        if rec is None:
            _composite(ef, ei, order, fs.opacity, fs.rgb, W, restricted, touched, imgs[vi], Tfin[vi], stopped)
        t3 = time.perf_counter()
        tm["compositing"] = tm.get("compositing", 0.0) + t3 - t2
        if len(ents):
            comp = np.ascontiguousarray(imgs[vi, :, :3] + Tfin[vi][:, None] * bg_a)
            dsum_v = np.ascontiguousarray(imgs[vi, :, 4])
            Mx = np.zeros((len(ents), 6, 6))
            opa = np.zeros(len(ents))
            w2 = np.zeros(len(ents))
            if rec is not None:
                _fisher_replay(ef, ei, ents, fs.opacity, fs.rgb, W, *rec, comp, dsum_v, float(depth_weight),
                               Mx, opa, w2)
            else:
                _fisher_pass(ef, ei, order, fs.opacity, fs.rgb, lut, W, restricted, touched, comp, dsum_v,
                             float(depth_weight), mk, Mx, opa, w2)
            _assemble(ei, ents, lut, fs.means, fs.rs, fs.color_live, pos, R, intr, Mx, opa, w2, fisher[vi])
            tm["fisher"] = tm.get("fisher", 0.0) + time.perf_counter() - t3
    rgb = imgs[..., :3] + Tfin[..., None] * bg_a
    acc, dsum = imgs[..., 3], imgs[..., 4]
    depth = np.where(acc > 0, dsum / np.where(acc > 0, acc, 1.0), 0.0)
    t: Callable[[np.ndarray], torch.Tensor] = lambda a: torch.from_numpy(np.ascontiguousarray(a))  # noqa: E731
    return RasterResult(rgb=t(rgb.reshape(V, H, W, 3)), depth=t(depth.reshape(V, H, W)),
                        depth_sum=t(dsum.reshape(V, H, W)), alpha=t(acc.reshape(V, H, W)), pairs=None,
                        fisher=None if fid is None else t(fisher), n_visible=n_visible, restricted=restricted,
                        timings=tm)
