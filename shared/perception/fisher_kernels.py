"""The Fisher numba kernels of the fused CPU rasteriser (shared.perception.fastraster).

Loop 4 of fastraster's docstring: per (view, splat) entry, the 6x6 matrix
    M = sum_p [ A2 e1 e1^T + lambda_D e2 e2^T ],  e1 = (G, 0),  e2 = (A_D G, w)
and the scalar opacity and colour sums, accumulated by one inlined helper (`_fisher_add`, written
once) either from the pairs the compositing recorded (`_fisher_replay`) or in a second front-to-back
pass (`_fisher_pass`); then F_theta = J[:, theta]^T M J[:, theta] with the analytic projection
Jacobian (`_proj_jac`, `_proj_jac_w`) in `_assemble`. The per-pair form it equals:
shared.perception.render.rasterize.

numba kernels: argument types are fixed at jit time from the float64 / int64 arrays the callers
(shared.perception.fastraster.rasterize_fast) build, so the defs carry
`# type: ignore[no-untyped-def]`, as in shared/planning/grid.py.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from shared.maps.splatmap import SH_C0
from shared.osutil import clear_stale_numba_cache
from shared.perception.raster_kernels import _pair_alpha
from shared.perception.render import ALPHA_MAX, DILATION, T_MIN

# numba's cache does not see edits of the modules compiled in here
clear_stale_numba_cache(__file__, ("shared.maps.splatmap", "shared.perception.raster_kernels",
                                   "shared.perception.render"))

_FISHER_ZERO = (0.0,) * 22  # an entry's sums before its first pair (see _fisher_add)


@njit(cache=True, nogil=True, inline="always")
def _fisher_add(acc, a_raw, T, dx, dy, qa, qb, qc, o, r, g, b, tz, d0, d1, d2, dd, lam_d):  # type: ignore[no-untyped-def]
    """One (pixel, splat) pair's terms added to its entry's sums; returns the new sums.

    acc (22): s00..s44, the upper triangle of sum c G G^T (15, row by row), c = A2 + lambda_D A_D^2;
    t0..t4, sum A_D w G (5); so, the opacity sum; sw, sum w^2. The pair: raw alpha a_raw, T in front
    of it, (dx, dy) from the splat's centre, conic (qa, qb, qc), opacity o, colour (r, g, b), depth tz;
    d0, d1, d2, dd: the pixel's final colour and depth sum less their inclusive sums up to this splat
    (S_pi). The one accumulation `_fisher_replay` and `_fisher_pass` share (inlined: the sums stay in
    registers).
    """
    (s00, s01, s02, s03, s04, s11, s12, s13, s14, s22, s23, s24, s33, s34, s44,
     t0, t1, t2, t3, t4, so, sw) = acc
    a = min(a_raw, ALPHA_MAX)
    w = a * T
    inv = 1.0 / (1.0 - a)
    A0 = r * T - d0 * inv
    A1 = g * T - d1 * inv
    A2c = b * T - d2 * inv
    Ad = tz * T - dd * inv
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
    return (s00, s01, s02, s03, s04, s11, s12, s13, s14, s22, s23, s24, s33, s34, s44,
            t0, t1, t2, t3, t4, so, sw)


@njit(cache=True, nogil=True, inline="always")
def _fisher_store(acc, lam_d, Mx, opa, w2, k):  # type: ignore[no-untyped-def]
    """An entry's sums (`_fisher_add`) added to its row k of M [K, 6, 6] (upper triangle), opa [K], w2 [K]."""
    (s00, s01, s02, s03, s04, s11, s12, s13, s14, s22, s23, s24, s33, s34, s44,
     t0, t1, t2, t3, t4, so, sw) = acc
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
def _fisher_replay(ef, ei, ents, opac, rgb, W, rec_p, rec_f, ent_start, ent_count, comp, dsum, lam_d, Mx, opa, w2):  # type: ignore[no-untyped-def]
    """`_fisher_pass` on the pairs `_composite_rec` recorded: the same sums, term for term (`_fisher_add`),
    for the asked entries only (no second compositing, no alpha re-evaluation)."""
    for k in range(ents.shape[0]):
        e = ents[k]
        i = ei[e, 0]
        u, v, qa, qb, qc, tz = ef[e, 0], ef[e, 1], ef[e, 2], ef[e, 3], ef[e, 4], ef[e, 5]
        o = opac[i]
        r, g, b = rgb[i, 0], rgb[i, 1], rgb[i, 2]
        acc = _FISHER_ZERO
        for q in range(ent_start[k], ent_start[k] + ent_count[k]):
            p = rec_p[q]
            dx = (p % W) + 0.5 - u
            dy = (p // W) + 0.5 - v
            acc = _fisher_add(acc, rec_f[q, 0], rec_f[q, 1], dx, dy, qa, qb, qc, o, r, g, b, tz,
                              comp[p, 0] - rec_f[q, 2], comp[p, 1] - rec_f[q, 3], comp[p, 2] - rec_f[q, 4],
                              dsum[p] - rec_f[q, 5], lam_d)
        _fisher_store(acc, lam_d, Mx, opa, w2, k)


@njit(cache=True, nogil=True)
def _fisher_pass(ef, ei, order, opac, rgb, lut, W, restrict, touched, comp, dsum, lam_d, mk, Mx, opa, w2):  # type: ignore[no-untyped-def]
    """Second front-to-back pass: accumulate M [K, 6, 6] (upper triangle), opa [K], w2 [K] for asked
    entries (mk[e] >= 0).

    comp [P, 3] the final colour (background included), dsum [P] the final depth sum.
    M has structure (e2 = (A_D G, w), e1 = (G, 0)): M[:5, :5] = sum c G G^T with
    c = A2 + lambda_D A_D^2, M[:5, 5] = lambda_D sum A_D w G, M[5, 5] = lambda_D sum w^2; an entry's
    sums (`_fisher_add`, the same as `_fisher_replay`'s) are kept in locals over its box and written
    once (the pixel loop is the hot loop).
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
        acc = _FISHER_ZERO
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
                acc = _fisher_add(acc, a_raw, T, dx, dy, qa, qb, qc, o, r, g, b, tz, comp[p, 0] - incl[p, 0],
                                  comp[p, 1] - incl[p, 1], comp[p, 2] - incl[p, 2], dsum[p] - incl[p, 3], lam_d)
        if k < 0:
            continue
        _fisher_store(acc, lam_d, Mx, opa, w2, k)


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
