"""The forward numba kernels of the fused CPU rasteriser (shared.perception.fastraster).

Loops 1 and 3 of fastraster's docstring: culling + projection (`_cull_project`, `_masked_rect`) and
front-to-back compositing (`_composite`; `_composite_rec` also records the asked entries' pairs for
shared.perception.fisher_kernels._fisher_replay), with the per-pair alpha `_pair_alpha` they and the
Fisher pass share. The model and its equations: shared.perception.render (the torch reference).

numba kernels: argument types are fixed at jit time from the float64 / int64 arrays the callers
(shared.perception.fastraster.rasterize_fast) build, so the defs carry
`# type: ignore[no-untyped-def]`, as in shared/planning/grid.py.
"""

from __future__ import annotations

import math

from numba import njit

from shared.osutil import clear_stale_numba_cache
from shared.perception.render import ALPHA_MAX, ALPHA_MIN, DILATION, SIGMA_K, T_MIN

# numba's cache does not see edits of the modules compiled in here
clear_stale_numba_cache(__file__, ("shared.perception.render",))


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
