"""Torch splat rasteriser (3DGS forward model) with the compositing terms the Fisher needs.

Model, per view (Kerbl et al. 2023, EWA splatting):
  camera point  t = W (mu - p),  W = R_wc^T;  mean2d m = (fx tx/tz + cx, fy ty/tz + cy)
  J = [[fx/tz, 0, -fx tx'/tz^2], [0, fy/tz, -fy ty'/tz^2]],  tx' = tz clamp(tx/tz, +-1.3 tan(fov_x/2))
  Sigma2d = J W Sigma W^T J^T + 0.3 I,  conic Q = Sigma2d^-1,  Sigma = R S S^T R^T
  alpha_pi = min(0.99, o_i exp(-0.5 d^T Q d)),  d = pixel centre - m
  a pair (pixel p, splat i) contributes iff d^T Q d <= 9 (3-sigma footprint) and alpha >= 1/255
  splats sorted by tz (front to back); T_pi = prod_{j<i} (1 - alpha_pj)
  compositing stops before the splat that would bring T below 1e-4 (3DGS's rule)
  C_p = sum_i w_pi c_i + T_p bg,  w = alpha T,  acc_p = sum_i w_pi,
  Dsum_p = sum_i w_pi tz_i,  depth_p = Dsum_p / acc_p (0 where acc_p = 0).
Culling: tz <= near or tz >= far, opacity < 1/255, or a 3-sigma box with no pixel centre
inside the image. Colours are the view-independent SH DC: c = clip(0.5 + C0 f_dc, 0, 1).

Layout: `rasterize(cameras, splats, ...)` is the fast path, vectorised over (view, pixel,
splat) pairs enumerated from each splat's axis-aligned footprint box; it batches several
views of the same size into one call. `render` is its one-view face;
shared.perception.render_reference.render_reference is a slow per-pixel Python loop kept as the
plainly correct model (tests hold them together). The Fisher of `shared.perception.fisher` is
computed inside `rasterize` from the same pairs.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, cast

import numpy as np
import torch

from shared.maps.splatmap import SH_C0, SplatMap
from shared.perception.camera import Camera

ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
T_MIN = 1e-4
DILATION = 0.3
SIGMA_K = 3.0
FOV_CLAMP = 1.3

# Fisher parameter groups, in column order of the packed [.., 10] Fisher
GROUPS = {"means": slice(0, 3), "log_scales": slice(3, 6), "opacity": slice(6, 7), "color": slice(7, 10)}


# ---------------------------------------------------------------------------------------
# splat parameters as tensors
# ---------------------------------------------------------------------------------------
@dataclass(eq=False)
class SplatTensors:
    """The trained parameters of a map as torch tensors (what the Fisher is taken w.r.t.)."""

    means: torch.Tensor  # [N, 3]
    quats: torch.Tensor  # [N, 4] unit (w, x, y, z)
    log_scales: torch.Tensor  # [N, 3]
    opacity_logits: torch.Tensor  # [N]
    sh_dc: torch.Tensor  # [N, 3]

    @staticmethod
    def from_map(m: SplatMap, dtype: torch.dtype = torch.float64, device: str | torch.device = "cpu") -> SplatTensors:
        t: Callable[[np.ndarray], torch.Tensor] = lambda a: torch.as_tensor(  # noqa: E731
            np.asarray(a, dtype=np.float64), dtype=dtype, device=device)
        return SplatTensors(t(m.means), t(m.unit_quats), t(m.log_scales), t(m.opacity_logits), t(m.sh_dc))

    @property
    def n(self) -> int:
        return int(self.means.shape[0])

    @property
    def dtype(self) -> torch.dtype:
        return self.means.dtype

    @property
    def device(self) -> torch.device:
        return self.means.device

    @cached_property
    def rotations(self) -> torch.Tensor:  # [N, 3, 3]
        return quat_to_rotmat(self.quats)

    @cached_property
    def covariances(self) -> torch.Tensor:  # [N, 3, 3]
        rs = self.rotations * torch.exp(self.log_scales)[:, None, :]
        return rs @ rs.transpose(1, 2)

    @cached_property
    def opacities(self) -> torch.Tensor:  # [N]
        return torch.sigmoid(self.opacity_logits)

    @cached_property
    def rgb(self) -> torch.Tensor:  # [N, 3]
        return torch.clamp(0.5 + SH_C0 * self.sh_dc, 0.0, 1.0)

    @cached_property
    def max_scale(self) -> torch.Tensor:  # [N]
        return torch.exp(self.log_scales.max(dim=1).values)


def as_splats(splats: SplatMap | SplatTensors, dtype: torch.dtype = torch.float64,
              device: str | torch.device = "cpu") -> SplatTensors:
    if isinstance(splats, SplatTensors):
        return splats
    if isinstance(splats, SplatMap):
        return SplatTensors.from_map(splats, dtype=dtype, device=device)
    raise TypeError(f"splats: expected a SplatMap or SplatTensors, got {type(splats).__name__}")


def quat_to_rotmat(q: torch.Tensor) -> torch.Tensor:
    """Unit quaternions (w, x, y, z) [..., 4] -> rotation matrices [..., 3, 3]."""
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


# ---------------------------------------------------------------------------------------
# projection of (view, splat) entries (batched; differentiated by torch.func.jvp)
# ---------------------------------------------------------------------------------------
def _project_many(theta: torch.Tensor, quat: torch.Tensor, pos: torch.Tensor, R_wc: torch.Tensor,
                  intr: torch.Tensor) -> torch.Tensor:
    """theta [M, 6] = (mu, log_s) -> [M, 8] = (u, v, Qa, Qb, Qc, tz, cov00, cov11), batched.

    quat [M, 4] unit, pos [M, 3], R_wc [M, 3, 3], intr [M, 6] = (fx, fy, cx, cy, lim_x, lim_y)
    with lim = 1.3 tan(half fov). Written with plain batched ops so that torch.func.jvp can
    give its Jacobian w.r.t. theta in one forward-mode pass.
    """
    mu, log_s = theta[:, :3], theta[:, 3:]
    t = torch.einsum("mk,mkj->mj", mu - pos, R_wc)
    tx, ty, tz = t.unbind(1)
    fx, fy, cx, cy, limx, limy = intr.unbind(1)
    txc = tz * torch.minimum(torch.maximum(tx / tz, -limx), limx)
    tyc = tz * torch.minimum(torch.maximum(ty / tz, -limy), limy)
    iz = 1.0 / tz
    # rows of T = J W (W = R_wc^T): T0 = fx/tz (r0 - txc/tz r2), T1 = fy/tz (r1 - tyc/tz r2), r_k = column k of R_wc
    r0, r1, r2 = R_wc[:, :, 0], R_wc[:, :, 1], R_wc[:, :, 2]
    T0 = (fx * iz)[:, None] * (r0 - (txc * iz)[:, None] * r2)
    T1 = (fy * iz)[:, None] * (r1 - (tyc * iz)[:, None] * r2)
    M = quat_to_rotmat(quat) * torch.exp(log_s)[:, None, :]  # R S
    a0 = torch.einsum("mk,mkj->mj", T0, M)
    a1 = torch.einsum("mk,mkj->mj", T1, M)
    c00 = (a0 * a0).sum(1) + DILATION
    c01 = (a0 * a1).sum(1)
    c11 = (a1 * a1).sum(1) + DILATION
    det = c00 * c11 - c01 * c01
    return torch.stack([fx * tx * iz + cx, fy * ty * iz + cy, c11 / det, -c01 / det, c00 / det, tz, c00, c11], 1)


def _project_jac(theta: torch.Tensor, quat: torch.Tensor, pos: torch.Tensor,  # [M, 6], [M, 4], [M, 3]
                R_wc: torch.Tensor, intr: torch.Tensor) -> torch.Tensor:  # [M, 3, 3], [M, 6]
    """d _project_many / d theta: [M, 8, 6], one forward-mode pass over the 6 tangents stacked."""
    M = theta.shape[0]
    rep: Callable[[torch.Tensor], torch.Tensor] = lambda x: x.repeat((6,) + (1,) * (x.dim() - 1))  # noqa: E731
    tang = torch.eye(6, dtype=theta.dtype, device=theta.device).repeat_interleave(M, 0)
    _, jv = cast(tuple[torch.Tensor, torch.Tensor],  # no has_aux: (primal out, tangent out)
                 torch.func.jvp(lambda th: _project_many(th, rep(quat), rep(pos), rep(R_wc), rep(intr)),
                                (rep(theta),), (tang,)))
    return jv.reshape(6, M, 8).permute(1, 2, 0)


def _camera_tensors(cams: list[Camera], dtype: torch.dtype, device: torch.device
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:  # pos, R, intr, near/far
    """Per-view tensors: pos [V, 3], R [V, 3, 3], intr [V, 6], nf [V, 2]."""
    pos = torch.as_tensor(np.stack([c.position for c in cams]), dtype=dtype, device=device)
    R = torch.as_tensor(np.stack([c.rotation for c in cams]), dtype=dtype, device=device)
    intr = torch.as_tensor(np.array([[c.fx, c.fy, c.cx, c.cy, FOV_CLAMP * c.tan_half_fov[0],
                                      FOV_CLAMP * c.tan_half_fov[1]] for c in cams]), dtype=dtype, device=device)
    nf = torch.as_tensor(np.array([[c.near, c.far] for c in cams]), dtype=dtype, device=device)
    return pos, R, intr, nf


# ---------------------------------------------------------------------------------------
# the fast path
# ---------------------------------------------------------------------------------------
@dataclass
class Pairs:
    """Contributing (pixel, splat) pairs of a batch of views, sorted by (view, pixel, depth)."""

    view: torch.Tensor  # [K] int64
    pixel: torch.Tensor  # [K] int64, row * W + col
    splat: torch.Tensor  # [K] int64, index into the splats
    alpha: torch.Tensor  # [K]
    T: torch.Tensor  # [K] transmittance in front of the splat
    weight: torch.Tensor  # [K] w = alpha T
    clamped: torch.Tensor  # [K] bool, alpha hit the 0.99 cap (zero derivative)


@dataclass
class RasterResult:
    rgb: torch.Tensor  # [V, H, W, 3]
    depth: torch.Tensor  # [V, H, W] expected depth Dsum / acc
    depth_sum: torch.Tensor  # [V, H, W] composited depth sum_i w_i tz_i (what the Fisher uses)
    alpha: torch.Tensor  # [V, H, W] accumulated alpha
    pairs: Pairs | None
    fisher: torch.Tensor | None  # [V, F, 10] for the asked splats (columns: GROUPS)
    n_visible: list[int]  # projected (not culled) splats per view
    restricted: bool  # images valid only on pixels touched by the asked splats
    timings: dict[str, float] = field(default_factory=dict)


def _enumerate_boxes(x0: torch.Tensor, x1: torch.Tensor, y0: torch.Tensor, y1: torch.Tensor  # [E] each
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Entries with inclusive pixel boxes -> (entry index, col, row) of every pixel in each box."""
    bw = (x1 - x0 + 1).clamp_min(0)
    bh = (y1 - y0 + 1).clamp_min(0)
    n = bw * bh
    total = int(n.sum())
    dev = x0.device
    if total == 0:
        z = torch.zeros(0, dtype=torch.int64, device=dev)
        return z, z, z
    e = torch.repeat_interleave(torch.arange(len(n), device=dev), n, output_size=total)
    start = torch.cumsum(n, 0) - n
    local = torch.arange(total, device=dev) - start[e]
    bwe = bw[e]
    return e, x0[e] + local % bwe, y0[e] + torch.div(local, bwe, rounding_mode="floor")


def _seg_excl_cumsum(x: torch.Tensor, seg_start: torch.Tensor) -> torch.Tensor:
    """Exclusive cumulative sum of x [K, ...] within segments; seg_start[k] = first index of k's segment."""
    cs = torch.cumsum(x, 0) - x
    return cs - cs[seg_start]


def rasterize(cams: list[Camera], splats: SplatMap | SplatTensors, *,
              bg: Sequence[float] | np.ndarray = (0.0, 0.0, 0.0),
              fisher_ids: torch.Tensor | np.ndarray | None = None, depth_weight: float = 0.0,
              restrict: bool = False, keep_pairs: bool = False, candidates: torch.Tensor | None = None,
              timings: dict[str, float] | None = None) -> RasterResult:
    """Render a batch of same-size views; optionally the diagonal Fisher of `fisher_ids`.

    fisher_ids: [F] splat indices whose Fisher to compute (all splats still occlude).
    depth_weight: weight of the composited depth channel in the Fisher (0: RGB only).
    restrict: with fisher_ids, composite only the pixels the asked splats touch (the Fisher is
        unchanged; images elsewhere are left empty and `restricted` is set).
    candidates: [C] splat indices that may be visible at all (a pre-cull the caller proved,
        e.g. all splats within the far range); None = every splat.
    """
    S = as_splats(splats)
    if not cams:
        raise ValueError("cams: expected at least one camera")
    H, W = cams[0].height, cams[0].width
    if any(c.height != H or c.width != W for c in cams):
        raise ValueError("cams: all cameras of one batch must have the same image size")
    V, P = len(cams), H * W
    dtype, dev = S.dtype, S.device
    tm: dict[str, float] = {} if timings is None else timings
    t0 = time.perf_counter()
    pos, Rwc, intr, nf = _camera_tensors(cams, dtype, dev)
    bg_t = torch.as_tensor(np.asarray(bg, dtype=np.float64), dtype=torch.float64, device=dev)

    # ---- culling: conservative box from the largest scale, then the EWA box ----------
    lut = None
    if fisher_ids is not None:
        fid = torch.as_tensor(np.asarray(fisher_ids) if not torch.is_tensor(fisher_ids) else fisher_ids,
                              device=dev).long().reshape(-1)
        lut = torch.full((S.n,), -1, dtype=torch.int64, device=dev)
        lut[fid] = torch.arange(len(fid), device=dev)
        n_f = len(fid)
    restricted = bool(restrict and lut is not None)
    full = torch.tensor([0, W - 1, 0, H - 1], device=dev).repeat(V, 1)  # [V, 4] pixel rect (x0, x1, y0, y1)

    def boxes(cand: torch.Tensor, rect: torch.Tensor) -> tuple[torch.Tensor, ...]:  # cand [C], rect [V, 4]
        """Entries (view, splat) whose 3-sigma EWA box has pixel centres inside rect[view]."""
        cand = cand[S.opacities[cand] >= ALPHA_MIN]
        pc = torch.einsum("nk,vkj->vnj", S.means[cand], Rwc) - torch.einsum("vk,vkj->vj", pos, Rwc)[:, None, :]
        tz = pc[..., 2]
        ok = (tz > nf[:, 0:1]) & (tz < nf[:, 1:2])
        tzs = torch.where(ok, tz, torch.ones_like(tz))
        smax2 = (S.max_scale[cand] ** 2)[None, :]
        for ax in (0, 1):
            f, c, lm = intr[:, ax, None], intr[:, 2 + ax, None], intr[:, 4 + ax, None]
            r = pc[..., ax] / tzs
            uu = f * r + c
            rc = torch.clamp(r, -lm, lm)
            bb = SIGMA_K * torch.sqrt((f / tzs) ** 2 * (1 + rc * rc) * smax2 + DILATION) + 1e-6
            ok &= (torch.ceil(uu - bb - 0.5) <= rect[:, 2 * ax + 1, None]) & (
                torch.floor(uu + bb - 0.5) >= rect[:, 2 * ax, None]
            )
        ev, ec = torch.nonzero(ok, as_tuple=True)
        ei = cand[ec]
        theta = torch.cat([S.means[ei], S.log_scales[ei]], 1)
        out = _project_many(theta, S.quats[ei], pos[ev], Rwc[ev], intr[ev])
        o = S.opacities[ei]
        k = torch.sqrt(2 * torch.log(255.0 * o).clamp_min(0)).clamp_max(SIGMA_K)
        ex, ey = k * torch.sqrt(out[:, 6]) + 1e-6, k * torch.sqrt(out[:, 7]) + 1e-6
        x0 = torch.maximum(torch.ceil(out[:, 0] - ex - 0.5).long(), rect[ev, 0])
        x1 = torch.minimum(torch.floor(out[:, 0] + ex - 0.5).long(), rect[ev, 1])
        y0 = torch.maximum(torch.ceil(out[:, 1] - ey - 0.5).long(), rect[ev, 2])
        y1 = torch.minimum(torch.floor(out[:, 1] + ey - 0.5).long(), rect[ev, 3])
        keep = (x1 >= x0) & (y1 >= y0)
        return ev, ei, theta, out, o, x0, x1, y0, y1, keep

    cand = torch.arange(S.n, device=dev) if candidates is None else torch.as_tensor(candidates, device=dev).long()
    rect = full
    if restricted:  # first the asked splats alone: their boxes bound the pixels that matter
        aev, _, _, _, _, ax0, ax1, ay0, ay1, akeep = boxes(fid, full)
        big = torch.full((V,), 1 << 30, dtype=torch.int64, device=dev)
        aev, ax0, ax1, ay0, ay1 = aev[akeep], ax0[akeep], ax1[akeep], ay0[akeep], ay1[akeep]
        rect = torch.stack([big.scatter_reduce(0, aev, ax0, "amin"), (-big).scatter_reduce(0, aev, ax1, "amax"),
                            big.scatter_reduce(0, aev, ay0, "amin"), (-big).scatter_reduce(0, aev, ay1, "amax")], 1)
    ev, ei, theta, out, o, x0, x1, y0, y1, keep = boxes(cand, rect)
    u, v, qa, qb, qc, z, c00, c11 = out.unbind(1)
    sel = torch.nonzero(keep).squeeze(1)
    n_visible = torch.bincount(ev[sel], minlength=V).tolist()
    # front-to-back within each view: sort by depth, then stably by view
    o1 = torch.argsort(z[sel], stable=True)
    sel = sel[o1[torch.argsort(ev[sel][o1], stable=True)]]
    ev, ei, u, v, qa, qb, qc, z, o = (a[sel] for a in (ev, ei, u, v, qa, qb, qc, z, o))
    theta_sel = theta[sel] if lut is not None else None
    x0, x1, y0, y1 = x0[sel], x1[sel], y0[sel], y1[sel]
    t1 = time.perf_counter()
    tm["culling"] = tm.get("culling", 0.0) + t1 - t0

    # ---- pairs ------------------------------------------------------------------------
    pe, px, py = _enumerate_boxes(x0, x1, y0, y1)
    dx = px.to(dtype) + 0.5 - u[pe]
    dy = py.to(dtype) + 0.5 - v[pe]
    m2 = qa[pe] * dx * dx + 2 * qb[pe] * dx * dy + qc[pe] * dy * dy
    a_raw = o[pe] * torch.exp(-0.5 * m2)
    good = (m2 <= SIGMA_K ** 2) & (a_raw >= ALPHA_MIN)
    gpix = ev[pe] * P + py * W + px
    if restricted:
        touched = torch.zeros(V * P, dtype=torch.bool, device=dev)
        touched[gpix[good & (cast(torch.Tensor, lut)[ei[pe]] >= 0)]] = True  # restricted: lut is set
        good &= touched[gpix]
    idx = torch.nonzero(good).squeeze(1)
    idx = idx[torch.argsort(gpix[idx], stable=True)]  # (pixel, depth) order: entries are depth-sorted
    pe, gpix, dx, dy, a_raw = pe[idx], gpix[idx], dx[idx], dy[idx], a_raw[idx]
    t2 = time.perf_counter()
    tm["pairs"] = tm.get("pairs", 0.0) + t2 - t1

    # ---- compositing (float64 cumulative sums) ------------------------------------------
    clamped = a_raw > ALPHA_MAX
    alpha = torch.clamp(a_raw, max=ALPHA_MAX)
    alpha64 = alpha.to(torch.float64)
    K = len(gpix)
    newseg = torch.ones(K, dtype=torch.bool, device=dev)
    if K > 1:
        newseg[1:] = gpix[1:] != gpix[:-1]
    seg_start = torch.cummax(torch.where(newseg, torch.arange(K, device=dev), 0), 0).values
    log1m = torch.log1p(-alpha64)
    logT = _seg_excl_cumsum(log1m, seg_start)
    live = (logT + log1m) >= math.log(T_MIN)  # T after this splat >= 1e-4: a prefix of each pixel
    if not bool(live.all()):
        li = torch.nonzero(live).squeeze(1)
        pe, gpix, dx, dy, alpha, alpha64, clamped, log1m, logT = (
            a[li] for a in (pe, gpix, dx, dy, alpha, alpha64, clamped, log1m, logT))
        K = len(gpix)
        newseg = torch.ones(K, dtype=torch.bool, device=dev)
        if K > 1:
            newseg[1:] = gpix[1:] != gpix[:-1]
        seg_start = torch.cummax(torch.where(newseg, torch.arange(K, device=dev), 0), 0).values
    T = torch.exp(logT)
    w = alpha64 * T
    gi = ei[pe]
    col = S.rgb[gi].to(torch.float64)
    zz = z[pe].to(torch.float64)
    f64: dict[str, Any] = dict(dtype=torch.float64, device=dev)
    rgb = torch.zeros(V * P, 3, **f64).index_add_(0, gpix, w[:, None] * col)
    acc = torch.zeros(V * P, **f64).index_add_(0, gpix, w)
    dsum = torch.zeros(V * P, **f64).index_add_(0, gpix, w * zz)
    Tfin = torch.exp(torch.zeros(V * P, **f64).index_add_(0, gpix, log1m))
    rgb = rgb + Tfin[:, None] * bg_t
    depth = torch.where(acc > 0, dsum / torch.where(acc > 0, acc, torch.ones_like(acc)), torch.zeros_like(acc))
    t3 = time.perf_counter()
    tm["compositing"] = tm.get("compositing", 0.0) + t3 - t2

    # ---- Fisher (closed form from the compositing weights) -----------------------------
    fisher = None
    if lut is not None:
        fisher = torch.zeros(V * n_f, 10, **f64)
        loc = lut[gi]
        fm = loc >= 0
        if bool(fm.any()):
            # colour / depth composited behind each pair (incl. background): S = C - inclusive cumsum
            wc = torch.cat([w[:, None] * col, (w * zz)[:, None]], 1)
            incl = _seg_excl_cumsum(wc, seg_start) + wc
            comp = torch.cat([rgb, dsum[:, None]], 1)
            fi = torch.nonzero(fm).squeeze(1)
            Sb = comp[gpix[fi]] - incl[fi]
            a_f, T_f, w_f = alpha64[fi], T[fi], w[fi]
            cz = torch.cat([col[fi], zz[fi, None]], 1)
            A = cz * T_f[:, None] - Sb / (1 - a_f)[:, None]  # dC/dalpha, [k, 4] (r, g, b, depth)
            # d alpha / d (u, v, Qa, Qb, Qc), zero where alpha is capped at 0.99
            live_a = torch.where(clamped[fi], 0.0, a_f)
            ddx, ddy = dx[fi].to(torch.float64), dy[fi].to(torch.float64)
            pef = pe[fi]
            Qa, Qb, Qc = (q[pef].to(torch.float64) for q in (qa, qb, qc))
            G = torch.stack([live_a * (Qa * ddx + Qb * ddy), live_a * (Qb * ddx + Qc * ddy),
                             -0.5 * live_a * ddx * ddx, -live_a * ddx * ddy, -0.5 * live_a * ddy * ddy], 1)
            # per-entry Jacobian of (u, v, Q, tz) w.r.t. (mu, log_s), only for entries with asked pairs
            ent, inv = torch.unique(pef, return_inverse=True)
            evv = ev[ent]
            theta_f = cast(torch.Tensor, theta_sel)  # set whenever lut is
            Jp = _project_jac(theta_f[ent], S.quats[ei[ent]], pos[evv], Rwc[evv], intr[evv]).to(torch.float64)
            g = torch.einsum("kj,kji->ki", G, Jp[inv, :5, :])  # d alpha / d theta, [k, 6]
            dz = Jp[inv, 5, :]  # d tz / d theta
            o_f = S.opacities[gi[fi]].to(torch.float64)
            g_op = live_a * (1 - o_f)
            A2 = (A[:, :3] ** 2).sum(1)
            geo = A2[:, None] * g * g + depth_weight * (A[:, 3:4] * g + w_f[:, None] * dz) ** 2
            opa = A2 * g_op * g_op + depth_weight * (A[:, 3] * g_op) ** 2
            inside = ((0.5 + SH_C0 * S.sh_dc[gi[fi]].to(torch.float64) > 0)
                      & (0.5 + SH_C0 * S.sh_dc[gi[fi]].to(torch.float64) < 1)).to(torch.float64)
            colf = (SH_C0 * w_f[:, None] * inside) ** 2
            rows = ev[pef] * n_f + loc[fi]
            fisher.index_add_(0, rows, torch.cat([geo, opa[:, None], colf], 1))
        fisher = fisher.reshape(V, n_f, 10)
    t4 = time.perf_counter()
    if lut is not None:
        tm["fisher"] = tm.get("fisher", 0.0) + t4 - t3

    pairs = None
    if keep_pairs:
        pairs = Pairs(view=ev[pe], pixel=gpix % P, splat=gi, alpha=alpha, T=T, weight=w, clamped=clamped)
    return RasterResult(rgb=rgb.reshape(V, H, W, 3), depth=depth.reshape(V, H, W),
                        depth_sum=dsum.reshape(V, H, W), alpha=acc.reshape(V, H, W), pairs=pairs,
                        fisher=fisher, n_visible=n_visible, restricted=restricted, timings=tm)


@dataclass
class RenderOutput:
    rgb: torch.Tensor  # [H, W, 3]
    depth: torch.Tensor  # [H, W] expected depth (alpha-weighted, normalised)
    depth_sum: torch.Tensor  # [H, W] composited depth sum_i w_i tz_i
    alpha: torch.Tensor  # [H, W] accumulated alpha
    pairs: Pairs  # contributing (pixel, splat) pairs, front to back per pixel


def render(camera: Camera, splats: SplatMap | SplatTensors,
           bg: Sequence[float] | np.ndarray = (0.0, 0.0, 0.0)) -> RenderOutput:
    """Render one view (fast path)."""
    r = rasterize([camera], splats, bg=bg, keep_pairs=True)
    return RenderOutput(rgb=r.rgb[0], depth=r.depth[0], depth_sum=r.depth_sum[0], alpha=r.alpha[0],
                        pairs=cast(Pairs, r.pairs))  # keep_pairs=True: pairs are set
