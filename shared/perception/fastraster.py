"""Fused numba rasteriser + diagonal Fisher: the CPU fast path under `FisherPrior`.

Same model as `shared.perception.render.rasterize` (its docstring has the equations; tests hold the
two together, and `rasterize` is itself held against `render_reference` and autograd).
Everything here is float64. One view at a time, four loops:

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

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from numba import njit

from shared.maps.splatmap import SH_C0, SplatMap
from shared.perception.camera import Camera
from shared.perception.render import (
    ALPHA_MAX,
    ALPHA_MIN,
    DILATION,
    FOV_CLAMP,
    SIGMA_K,
    T_MIN,
    RasterResult,
    SplatTensors,
    as_splats,
    quat_to_rotmat,
)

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


# ---------------------------------------------------------------------------------------
# kernels (numba: argument types are fixed at jit time from the float64 / int64 arrays the
# callers build, so the defs carry `# type: ignore[no-untyped-def]`, as in shared/planning/grid.py)
# ---------------------------------------------------------------------------------------
@njit(cache=True, nogil=True)
def _cull_project(means, rs, opac, smax, sel, pos, R, intr, near, far, rect, ef, ei):  # type: ignore[no-untyped-def]
    """Entries (splat, box) of the candidates `sel` whose 3-sigma EWA box meets rect.

    ef [C, 6] out: u, v, Qa, Qb, Qc, tz;  ei [C, 5] out: splat, x0, x1, y0, y1.  Returns the count.
    """
    fx, fy, cx, cy, limx, limy = intr[0], intr[1], intr[2], intr[3], intr[4], intr[5]
    n = 0
    for s in range(sel.shape[0]):
        i = sel[s]
        o = opac[i]
        if o < ALPHA_MIN:
            continue
        d0, d1, d2 = means[i, 0] - pos[0], means[i, 1] - pos[1], means[i, 2] - pos[2]
        tz = d0 * R[0, 2] + d1 * R[1, 2] + d2 * R[2, 2]
        if not (tz > near and tz < far):
            continue
        tx = d0 * R[0, 0] + d1 * R[1, 0] + d2 * R[2, 0]
        ty = d0 * R[0, 1] + d1 * R[1, 1] + d2 * R[2, 1]
        iz = 1.0 / tz
        rx, ry = tx * iz, ty * iz
        rcx = min(max(rx, -limx), limx)
        rcy = min(max(ry, -limy), limy)
        sm2 = smax[i] * smax[i]
        uu = fx * rx + cx
        bb = SIGMA_K * math.sqrt((fx * iz) ** 2 * (1 + rcx * rcx) * sm2 + DILATION) + 1e-6
        if math.ceil(uu - bb - 0.5) > rect[1] or math.floor(uu + bb - 0.5) < rect[0]:
            continue
        vv = fy * ry + cy
        bb = SIGMA_K * math.sqrt((fy * iz) ** 2 * (1 + rcy * rcy) * sm2 + DILATION) + 1e-6
        if math.ceil(vv - bb - 0.5) > rect[3] or math.floor(vv + bb - 0.5) < rect[2]:
            continue
        a00 = a01 = a02 = a10 = a11 = a12 = 0.0
        for k in range(3):
            t0 = fx * iz * (R[k, 0] - rcx * R[k, 2])
            t1 = fy * iz * (R[k, 1] - rcy * R[k, 2])
            a00 += t0 * rs[i, k, 0]
            a01 += t0 * rs[i, k, 1]
            a02 += t0 * rs[i, k, 2]
            a10 += t1 * rs[i, k, 0]
            a11 += t1 * rs[i, k, 1]
            a12 += t1 * rs[i, k, 2]
        c00 = a00 * a00 + a01 * a01 + a02 * a02 + DILATION
        c01 = a00 * a10 + a01 * a11 + a02 * a12
        c11 = a10 * a10 + a11 * a11 + a12 * a12 + DILATION
        det = c00 * c11 - c01 * c01
        kk = min(SIGMA_K, math.sqrt(2.0 * max(math.log(255.0 * o), 0.0)))
        ex = kk * math.sqrt(c00) + 1e-6
        ey = kk * math.sqrt(c11) + 1e-6
        x0 = max(int(math.ceil(uu - ex - 0.5)), rect[0])
        x1 = min(int(math.floor(uu + ex - 0.5)), rect[1])
        y0 = max(int(math.ceil(vv - ey - 0.5)), rect[2])
        y1 = min(int(math.floor(vv + ey - 0.5)), rect[3])
        if x1 < x0 or y1 < y0:
            continue
        ef[n, 0], ef[n, 1], ef[n, 2], ef[n, 3], ef[n, 4], ef[n, 5] = uu, vv, c11 / det, -c01 / det, c00 / det, tz
        ei[n, 0], ei[n, 1], ei[n, 2], ei[n, 3], ei[n, 4] = i, x0, x1, y0, y1
        n += 1
    return n


def _sorted_unique(ids: object) -> np.ndarray:
    """ids as sorted unique int64 indices; an already sorted unique array (arange, a mask's
    nonzero) is passed through after an O(N) check instead of np.unique's O(N log N) sort
    (3.4 s per batch at 6M splats)."""
    a = np.asarray(ids.cpu() if torch.is_tensor(ids) else ids, dtype=np.int64).reshape(-1)
    if a.size < 2 or bool(np.all(a[1:] > a[:-1])):
        return a
    return np.unique(a)


@njit(cache=True, nogil=True)
def _masked_rect(ef, ei, n, lut, W, H, rect):  # type: ignore[no-untyped-def]
    """Bounding pixel rect of the entries of asked splats (lut >= 0); False if there are none."""
    x0, x1, y0, y1 = W, -1, H, -1
    for e in range(n):
        if lut[ei[e, 0]] >= 0:
            x0, x1 = min(x0, ei[e, 1]), max(x1, ei[e, 2])
            y0, y1 = min(y0, ei[e, 3]), max(y1, ei[e, 4])
    rect[0], rect[1], rect[2], rect[3] = x0, x1, y0, y1
    return x1 >= x0


@njit(cache=True, nogil=True, inline="always")
def _pair_alpha(qa, qb, qc, dx, dy, o):  # type: ignore[no-untyped-def]
    """Raw alpha of a splat at pixel offset (dx, dy), or 0 where the pair does not
    contribute (beyond SIGMA_K or below ALPHA_MIN; ALPHA_MIN > 0)."""
    m2 = qa * dx * dx + 2 * qb * dx * dy + qc * dy * dy
    if m2 > SIGMA_K * SIGMA_K:
        return 0.0
    a = o * math.exp(-0.5 * m2)
    return a if a >= ALPHA_MIN else 0.0


@njit(cache=True, nogil=True)
def _touched(ef, ei, n, lut, opac, W, touched):  # type: ignore[no-untyped-def]
    """Mark the pixels where an asked splat has a contributing pair (m2 <= 9, alpha >= 1/255)."""
    for e in range(n):
        i = ei[e, 0]
        if lut[i] < 0:
            continue
        u, v, qa, qb, qc = ef[e, 0], ef[e, 1], ef[e, 2], ef[e, 3], ef[e, 4]
        o = opac[i]
        for py in range(ei[e, 3], ei[e, 4] + 1):
            dy = py + 0.5 - v
            for px in range(ei[e, 1], ei[e, 2] + 1):
                dx = px + 0.5 - u
                if _pair_alpha(qa, qb, qc, dx, dy, o) > 0.0:
                    touched[py * W + px] = True


@njit(cache=True, nogil=True)
def _composite(ef, ei, order, opac, rgb, W, restrict, touched, img, Tr, stopped):  # type: ignore[no-untyped-def]
    """Front-to-back compositing: img [P, 5] += (w c, w, w tz); Tr (transmittance, starts at 1), stopped [P]."""
    for oi in range(order.shape[0]):
        e = order[oi]
        i = ei[e, 0]
        u, v, qa, qb, qc, tz = ef[e, 0], ef[e, 1], ef[e, 2], ef[e, 3], ef[e, 4], ef[e, 5]
        o = opac[i]
        r, g, b = rgb[i, 0], rgb[i, 1], rgb[i, 2]
        for py in range(ei[e, 3], ei[e, 4] + 1):
            dy = py + 0.5 - v
            for px in range(ei[e, 1], ei[e, 2] + 1):
                p = py * W + px
                if stopped[p] or (restrict and not touched[p]):
                    continue
                dx = px + 0.5 - u
                a = _pair_alpha(qa, qb, qc, dx, dy, o)
                if a == 0.0:
                    continue
                a = min(a, ALPHA_MAX)
                T = Tr[p]
                T1 = T * (1.0 - a)
                if T1 < T_MIN:
                    stopped[p] = True
                    continue
                w = a * T
                img[p, 0] += w * r
                img[p, 1] += w * g
                img[p, 2] += w * b
                img[p, 3] += w
                img[p, 4] += w * tz
                Tr[p] = T1


@njit(cache=True, nogil=True)
def _composite_rec(ef, ei, order, opac, rgb, W, restrict, touched, img, Tr, stopped, mk, rec_p, rec_f, ent_start,  # type: ignore[no-untyped-def]
                   ent_count):
    """`_composite`, recording every contributing pair of an asked entry (mk[e] = k >= 0): its pixel
    (rec_p), raw alpha, T before it and the inclusive sums (sum_{j<=i} w c, sum_{j<=i} w tz) just after
    it (rec_f [., 6]); entry k's pairs are rec[ent_start[k] : ent_start[k] + ent_count[k]]. These are
    exactly the values the second front-to-back pass of `_fisher_pass` re-derives, so `_fisher_replay`
    needs no second compositing. Returns the number of pairs recorded."""
    c = 0
    for oi in range(order.shape[0]):
        e = order[oi]
        i = ei[e, 0]
        k = mk[e]
        if k >= 0:
            ent_start[k] = c
        u, v, qa, qb, qc, tz = ef[e, 0], ef[e, 1], ef[e, 2], ef[e, 3], ef[e, 4], ef[e, 5]
        o = opac[i]
        r, g, b = rgb[i, 0], rgb[i, 1], rgb[i, 2]
        for py in range(ei[e, 3], ei[e, 4] + 1):
            dy = py + 0.5 - v
            for px in range(ei[e, 1], ei[e, 2] + 1):
                p = py * W + px
                if stopped[p] or (restrict and not touched[p]):
                    continue
                dx = px + 0.5 - u
                a_raw = _pair_alpha(qa, qb, qc, dx, dy, o)
                if a_raw == 0.0:
                    continue
                a = min(a_raw, ALPHA_MAX)
                T = Tr[p]
                T1 = T * (1.0 - a)
                if T1 < T_MIN:
                    stopped[p] = True
                    continue
                w = a * T
                img[p, 0] += w * r
                img[p, 1] += w * g
                img[p, 2] += w * b
                img[p, 3] += w
                img[p, 4] += w * tz
                Tr[p] = T1
                if k >= 0:
                    rec_p[c] = p
                    rec_f[c, 0] = a_raw
                    rec_f[c, 1] = T
                    rec_f[c, 2] = img[p, 0]
                    rec_f[c, 3] = img[p, 1]
                    rec_f[c, 4] = img[p, 2]
                    rec_f[c, 5] = img[p, 4]
                    c += 1
        if k >= 0:
            ent_count[k] = c - ent_start[k]
    return c


@njit(cache=True, nogil=True)
def _fisher_replay(ef, ei, ents, opac, rgb, W, rec_p, rec_f, ent_start, ent_count, comp, dsum, lam_d, Mx, opa, w2):  # type: ignore[no-untyped-def]
    """`_fisher_pass` on the pairs `_composite_rec` recorded: the same sums, term for term, for the
    asked entries only (no second compositing, no alpha re-evaluation)."""
    for k in range(ents.shape[0]):
        e = ents[k]
        i = ei[e, 0]
        u, v, qa, qb, qc, tz = ef[e, 0], ef[e, 1], ef[e, 2], ef[e, 3], ef[e, 4], ef[e, 5]
        o = opac[i]
        r, g, b = rgb[i, 0], rgb[i, 1], rgb[i, 2]
        s00 = s01 = s02 = s03 = s04 = s11 = s12 = s13 = s14 = 0.0
        s22 = s23 = s24 = s33 = s34 = s44 = 0.0
        t0 = t1 = t2 = t3 = t4 = 0.0
        so = sw = 0.0
        for q in range(ent_start[k], ent_start[k] + ent_count[k]):
            p = rec_p[q]
            a_raw, T = rec_f[q, 0], rec_f[q, 1]
            dx = (p % W) + 0.5 - u
            dy = (p // W) + 0.5 - v
            a = min(a_raw, ALPHA_MAX)
            w = a * T
            inv = 1.0 / (1.0 - a)
            A0 = r * T - (comp[p, 0] - rec_f[q, 2]) * inv
            A1 = g * T - (comp[p, 1] - rec_f[q, 3]) * inv
            A2c = b * T - (comp[p, 2] - rec_f[q, 4]) * inv
            Ad = tz * T - (dsum[p] - rec_f[q, 5]) * inv
            la = 0.0 if a_raw > ALPHA_MAX else a
            g0 = la * (qa * dx + qb * dy)
            g1 = la * (qb * dx + qc * dy)
            g2 = -0.5 * la * dx * dx
            g3 = -la * dx * dy
            g4 = -0.5 * la * dy * dy
            c = A0 * A0 + A1 * A1 + A2c * A2c + lam_d * Ad * Ad
            h0, h1, h2, h3, h4 = c * g0, c * g1, c * g2, c * g3, c * g4
            s00 += h0 * g0
            s01 += h0 * g1
            s02 += h0 * g2
            s03 += h0 * g3
            s04 += h0 * g4
            s11 += h1 * g1
            s12 += h1 * g2
            s13 += h1 * g3
            s14 += h1 * g4
            s22 += h2 * g2
            s23 += h2 * g3
            s24 += h2 * g4
            s33 += h3 * g3
            s34 += h3 * g4
            s44 += h4 * g4
            cw = Ad * w
            t0 += cw * g0
            t1 += cw * g1
            t2 += cw * g2
            t3 += cw * g3
            t4 += cw * g4
            go = la * (1.0 - o)
            so += c * go * go
            sw += w * w
        Mx[k, 0, 0] += s00
        Mx[k, 0, 1] += s01
        Mx[k, 0, 2] += s02
        Mx[k, 0, 3] += s03
        Mx[k, 0, 4] += s04
        Mx[k, 1, 1] += s11
        Mx[k, 1, 2] += s12
        Mx[k, 1, 3] += s13
        Mx[k, 1, 4] += s14
        Mx[k, 2, 2] += s22
        Mx[k, 2, 3] += s23
        Mx[k, 2, 4] += s24
        Mx[k, 3, 3] += s33
        Mx[k, 3, 4] += s34
        Mx[k, 4, 4] += s44
        Mx[k, 0, 5] += lam_d * t0
        Mx[k, 1, 5] += lam_d * t1
        Mx[k, 2, 5] += lam_d * t2
        Mx[k, 3, 5] += lam_d * t3
        Mx[k, 4, 5] += lam_d * t4
        Mx[k, 5, 5] += lam_d * sw
        opa[k] += so
        w2[k] += sw


@njit(cache=True, nogil=True)
def _fisher_pass(ef, ei, order, opac, rgb, lut, W, restrict, touched, comp, dsum, lam_d, mk, Mx, opa, w2):  # type: ignore[no-untyped-def]
    """Second front-to-back pass: accumulate M [K, 6, 6] (upper triangle), opa [K], w2 [K] for asked
    entries (mk[e] >= 0).

    comp [P, 3] the final colour (background included), dsum [P] the final depth sum.
    M has structure (e2 = (A_D G, w), e1 = (G, 0)): M[:5, :5] = sum c G G^T with
    c = A2 + lambda_D A_D^2, M[:5, 5] = lambda_D sum A_D w G, M[5, 5] = lambda_D sum w^2; an entry's
    sums are kept in locals over its box and written once (the pixel loop is the hot loop).
    """
    P = comp.shape[0]
    Tr = np.ones(P)
    stopped = np.zeros(P, dtype=np.bool_)
    incl = np.zeros((P, 4))
    for oi in range(order.shape[0]):
        e = order[oi]
        i = ei[e, 0]
        k = mk[e]
        u, v, qa, qb, qc, tz = ef[e, 0], ef[e, 1], ef[e, 2], ef[e, 3], ef[e, 4], ef[e, 5]
        o = opac[i]
        r, g, b = rgb[i, 0], rgb[i, 1], rgb[i, 2]
        s00 = s01 = s02 = s03 = s04 = s11 = s12 = s13 = s14 = 0.0
        s22 = s23 = s24 = s33 = s34 = s44 = 0.0
        t0 = t1 = t2 = t3 = t4 = 0.0
        so = sw = 0.0
        for py in range(ei[e, 3], ei[e, 4] + 1):
            dy = py + 0.5 - v
            for px in range(ei[e, 1], ei[e, 2] + 1):
                p = py * W + px
                if stopped[p] or (restrict and not touched[p]):
                    continue
                dx = px + 0.5 - u
                a_raw = _pair_alpha(qa, qb, qc, dx, dy, o)
                if a_raw == 0.0:
                    continue
                a = min(a_raw, ALPHA_MAX)
                T = Tr[p]
                T1 = T * (1.0 - a)
                if T1 < T_MIN:
                    stopped[p] = True
                    continue
                w = a * T
                incl[p, 0] += w * r
                incl[p, 1] += w * g
                incl[p, 2] += w * b
                incl[p, 3] += w * tz
                Tr[p] = T1
                if k < 0:
                    continue
                inv = 1.0 / (1.0 - a)
                A0 = r * T - (comp[p, 0] - incl[p, 0]) * inv
                A1 = g * T - (comp[p, 1] - incl[p, 1]) * inv
                A2c = b * T - (comp[p, 2] - incl[p, 2]) * inv
                Ad = tz * T - (dsum[p] - incl[p, 3]) * inv
                la = 0.0 if a_raw > ALPHA_MAX else a
                g0 = la * (qa * dx + qb * dy)
                g1 = la * (qb * dx + qc * dy)
                g2 = -0.5 * la * dx * dx
                g3 = -la * dx * dy
                g4 = -0.5 * la * dy * dy
                c = A0 * A0 + A1 * A1 + A2c * A2c + lam_d * Ad * Ad
                h0, h1, h2, h3, h4 = c * g0, c * g1, c * g2, c * g3, c * g4
                s00 += h0 * g0
                s01 += h0 * g1
                s02 += h0 * g2
                s03 += h0 * g3
                s04 += h0 * g4
                s11 += h1 * g1
                s12 += h1 * g2
                s13 += h1 * g3
                s14 += h1 * g4
                s22 += h2 * g2
                s23 += h2 * g3
                s24 += h2 * g4
                s33 += h3 * g3
                s34 += h3 * g4
                s44 += h4 * g4
                cw = Ad * w
                t0 += cw * g0
                t1 += cw * g1
                t2 += cw * g2
                t3 += cw * g3
                t4 += cw * g4
                go = la * (1.0 - o)
                so += c * go * go
                sw += w * w
        if k < 0:
            continue
        Mx[k, 0, 0] += s00
        Mx[k, 0, 1] += s01
        Mx[k, 0, 2] += s02
        Mx[k, 0, 3] += s03
        Mx[k, 0, 4] += s04
        Mx[k, 1, 1] += s11
        Mx[k, 1, 2] += s12
        Mx[k, 1, 3] += s13
        Mx[k, 1, 4] += s14
        Mx[k, 2, 2] += s22
        Mx[k, 2, 3] += s23
        Mx[k, 2, 4] += s24
        Mx[k, 3, 3] += s33
        Mx[k, 3, 4] += s34
        Mx[k, 4, 4] += s44
        Mx[k, 0, 5] += lam_d * t0
        Mx[k, 1, 5] += lam_d * t1
        Mx[k, 2, 5] += lam_d * t2
        Mx[k, 3, 5] += lam_d * t3
        Mx[k, 4, 5] += lam_d * t4
        Mx[k, 5, 5] += lam_d * sw
        opa[k] += so
        w2[k] += sw


@njit(cache=True, nogil=True)
def _proj_jac(mu, rs, pos, R, intr, J):  # type: ignore[no-untyped-def]
    """J [6, 6] = d(u, v, Qa, Qb, Qc, tz) / d(mu [3], log s [3]) of one splat in one view (analytic)."""
    _proj_jac_w(mu, rs, pos, R, intr, J, np.empty((8, 3)))


@njit(cache=True, nogil=True)
def _proj_jac_w(mu, rs, pos, R, intr, J, wk):  # type: ignore[no-untyped-def]
    """`_proj_jac` with a caller's work buffer wk [8, 3] (no allocation per entry: it runs once per
    (view, asked splat), tens of thousands of times per direction update)."""
    fx, fy, limx, limy = intr[0], intr[1], intr[4], intr[5]
    d0, d1, d2 = mu[0] - pos[0], mu[1] - pos[1], mu[2] - pos[2]
    tx = d0 * R[0, 0] + d1 * R[1, 0] + d2 * R[2, 0]
    ty = d0 * R[0, 1] + d1 * R[1, 1] + d2 * R[2, 1]
    tz = d0 * R[0, 2] + d1 * R[1, 2] + d2 * R[2, 2]
    iz = 1.0 / tz
    rx, ry = tx * iz, ty * iz
    free_x = -limx < rx < limx
    free_y = -limy < ry < limy
    rcx = min(max(rx, -limx), limx)
    rcy = min(max(ry, -limy), limy)
    T0, T1, dT0, dT1, a0, a1, da0, da1 = wk[0], wk[1], wk[2], wk[3], wk[4], wk[5], wk[6], wk[7]
    for k in range(3):
        T0[k] = fx * iz * (R[k, 0] - rcx * R[k, 2])
        T1[k] = fy * iz * (R[k, 1] - rcy * R[k, 2])
    for j in range(3):  # a = T @ rs
        a0[j] = T0[0] * rs[0, j] + T0[1] * rs[1, j] + T0[2] * rs[2, j]
        a1[j] = T1[0] * rs[0, j] + T1[1] * rs[1, j] + T1[2] * rs[2, j]
    c00 = a0[0] * a0[0] + a0[1] * a0[1] + a0[2] * a0[2] + DILATION
    c01 = a0[0] * a1[0] + a0[1] * a1[1] + a0[2] * a1[2]
    c11 = a1[0] * a1[0] + a1[1] * a1[1] + a1[2] * a1[2] + DILATION
    det = c00 * c11 - c01 * c01
    idet2 = 1.0 / (det * det)
    for col in range(6):
        if col < 3:
            dtx, dty, dtz = R[col, 0], R[col, 1], R[col, 2]
            diz = -iz * iz * dtz
            drx_raw = dtx * iz + tx * diz
            dry_raw = dty * iz + ty * diz
            drx = drx_raw if free_x else 0.0
            dry = dry_raw if free_y else 0.0
            for k in range(3):
                dT0[k] = fx * (diz * (R[k, 0] - rcx * R[k, 2]) - iz * drx * R[k, 2])
                dT1[k] = fy * (diz * (R[k, 1] - rcy * R[k, 2]) - iz * dry * R[k, 2])
            for j in range(3):
                da0[j] = dT0[0] * rs[0, j] + dT0[1] * rs[1, j] + dT0[2] * rs[2, j]
                da1[j] = dT1[0] * rs[0, j] + dT1[1] * rs[1, j] + dT1[2] * rs[2, j]
            dc00 = 2.0 * (a0[0] * da0[0] + a0[1] * da0[1] + a0[2] * da0[2])
            dc01 = ((da0[0] * a1[0] + da0[1] * a1[1] + da0[2] * a1[2])
                    + (a0[0] * da1[0] + a0[1] * da1[1] + a0[2] * da1[2]))
            dc11 = 2.0 * (a1[0] * da1[0] + a1[1] * da1[1] + a1[2] * da1[2])
            J[0, col] = fx * drx_raw
            J[1, col] = fy * dry_raw
            J[5, col] = dtz
        else:
            j = col - 3
            dc00 = 2.0 * a0[j] * a0[j]
            dc01 = 2.0 * a0[j] * a1[j]
            dc11 = 2.0 * a1[j] * a1[j]
            J[0, col] = J[1, col] = J[5, col] = 0.0
        ddet = dc00 * c11 + c00 * dc11 - 2.0 * c01 * dc01
        J[2, col] = (dc11 * det - c11 * ddet) * idet2
        J[3, col] = -(dc01 * det - c01 * ddet) * idet2
        J[4, col] = (dc00 * det - c00 * ddet) * idet2


@njit(cache=True, nogil=True)
def _assemble(ei, ents, lut, means, rs, color_live, pos, R, intr, Mx, opa, w2, out):  # type: ignore[no-untyped-def]
    """out [F, 10] += the Fisher of the asked entries `ents` (their rows of Mx, opa, w2)."""
    J = np.zeros((6, 6))
    wk = np.empty((8, 3))
    c02 = SH_C0 * SH_C0
    for k in range(ents.shape[0]):
        i = ei[ents[k], 0]
        row = lut[i]
        _proj_jac_w(means[i], rs[i], pos, R, intr, J, wk)
        for a in range(6):  # symmetrise the upper triangle
            for b in range(a):
                Mx[k, a, b] = Mx[k, b, a]
        for th in range(6):
            s = 0.0
            for a in range(6):
                ja = J[a, th]
                if ja == 0.0:
                    continue
                for b in range(6):
                    s += ja * Mx[k, a, b] * J[b, th]
            out[row, th] += s
        out[row, 6] += opa[k]
        for c in range(3):
            out[row, 7 + c] += c02 * w2[k] * color_live[i, c]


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
