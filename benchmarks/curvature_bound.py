"""How large a certified curvature bound of h_s would be on a surrounded stand-in (issue 31: fewer samples
on the backup row's stopping segment; not built, see docs/experiments/barrier/README.md).

    python -m benchmarks.curvature_bound [--scene indoor_500k] [--points 40] [--check 20000]

Along a line p(t) = p0 + t e (|e| = 1) the soft-min's second derivative is

    h'' = sum_i w_i rho_i'' - beta Var_w(rho_i')  >=  min_i (rho_i'' - beta rho_i'^2)
        >=  -max_i (K_i + beta |grad rho_i|^2)

(w the soft-min weights, >= 0 with sum 1), over EVERY splat: no weight needs bounding. With
rho_i = m - c s - r_v, m = |mu_i - p| (convex along the line), s = sqrt(u^T Sigma_i u + sigma_i^2),
u = (mu_i - p) / m: u' = -(I - u u^T) e / m, |u'| <= 1/m, |u''| <= 3/m^2, and with Cauchy-Schwarz in
Sigma's inner product

    s'' <= Q'' / (2 s) <= lambda_max / (m^2 s) + 3 sqrt(lambda_max) / m^2,   so   rho_i'' >= -K_i,
    K_i = c (lambda_max,i / (m^2 s) + 3 sqrt(lambda_max,i) / m^2).

This script (1) checks the s'' inequality against central differences on `--check` random splats and
lines; (2) at `--points` states of benchmarks.barrier --indoor's legs, over all splats of the scene,
reports max_i K_i, beta max_i |grad rho_i|^2 (both at the point: a certificate over a segment needs them
over it, m >= the distance from mu_i to the segment and s from below), their sum M, and the interval
length sqrt(8 tol / M) that min(h_a, h_b) - M w^2 / 8 >= min h - tol would allow at tol = BACKUP_TOL,
against the gradient bound's 2 tol / G. Writes docs/experiments/barrier/indoor/curvature/latest.json.
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np

from benchmarks.barrier_room import walk
from benchmarks.provenance import RUN_COMMIT, machine
from benchmarks.results import archive_previous, latest
from shared.maps.scenes import make_scene
from shared.params import Params
from shared.safety.barrier import BruteForceBarrier
from shared.safety.cbf import BACKUP_TOL
from shared.safety.risk import avar_coeff, splat_risk


def _s_along(p0: np.ndarray, e: np.ndarray, cov: np.ndarray, var: float, t: float) -> float:
    """s = sqrt(u^T Sigma u + sigma^2) of a splat at the origin, seen from p0 + t e."""
    w = -(p0 + t * e)
    u = w / np.linalg.norm(w)
    return float(np.sqrt(u @ cov @ u + var))


def check_s_bound(n: int, seed: int = 0) -> float:
    """The largest s'' / (lambda_max / (m^2 s) + 3 sqrt(lambda_max) / m^2) over n random splats (scales
    1 mm - 0.3 m, random axes, sigma^2 up to 1e-4) and lines (0.03-1 m from the centre): <= 1 where the
    bound holds (s'' by central differences)."""
    rng = np.random.default_rng(seed)
    worst = -math.inf
    for _ in range(n):
        scales = 10.0 ** rng.uniform(-3.0, -0.5, 3)
        axes, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        cov = axes @ np.diag(scales ** 2) @ axes.T
        var = float(rng.uniform(0.0, 1e-4))
        p0 = rng.normal(size=3)
        p0 *= 10.0 ** rng.uniform(-1.5, 0.0) / np.linalg.norm(p0)
        e = rng.normal(size=3)
        e /= np.linalg.norm(e)
        step = 1e-5 * float(np.linalg.norm(p0))
        s0 = _s_along(p0, e, cov, var, 0.0)
        s2 = (_s_along(p0, e, cov, var, step) - 2.0 * s0 + _s_along(p0, e, cov, var, -step)) / step ** 2
        m = float(np.linalg.norm(p0))
        lam = float(scales.max() ** 2)
        worst = max(worst, s2 / (lam / (m * m * s0) + 3.0 * math.sqrt(lam) / (m * m)))
    return worst


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", default="indoor_500k")
    ap.add_argument("--points", type=int, default=40)
    ap.add_argument("--check", type=int, default=20000)
    a = ap.parse_args(argv)
    prm = Params()
    worst = check_s_bound(a.check)
    sm = make_scene(a.scene).map
    bf = BruteForceBarrier(sm, prm.eps, prm.beta, prm.r_v)
    c = avar_coeff(prm.eps)
    lam_max = np.linalg.eigvalsh(bf.covs)[:, -1]
    var = np.zeros(bf.n_splats) if bf.pos_var is None else bf.pos_var
    pts = walk(sm, 4, 100, seed=7)
    rows = []
    for p in pts[np.random.default_rng(1).choice(len(pts), a.points, replace=False)]:
        rho, grad, _ = splat_risk(p, bf.means, bf.covs, bf.pos_var, prm.eps, prm.r_v)
        w = bf.means - p
        m = np.linalg.norm(w, axis=1)
        u = w / m[:, None]
        s = np.sqrt(np.einsum("ni,nij,nj->n", u, bf.covs, u) + var)
        k_max = float((c * (lam_max / (m * m * s) + 3.0 * np.sqrt(lam_max) / (m * m))).max())
        bg2 = float(prm.beta * np.einsum("ni,ni->n", grad, grad).max())
        g = math.sqrt(bg2 / prm.beta)
        big_m = k_max + bg2
        rows.append({"h": bf.h(p), "K_max": k_max, "beta_G2": bg2, "M": big_m,
                     "w_curvature_m": math.sqrt(8.0 * BACKUP_TOL / big_m), "w_gradient_m": 2.0 * BACKUP_TOL / g})
    med = {k: float(np.median([r[k] for r in rows])) for k in rows[0]}
    out = {"machine": machine(), "commit": RUN_COMMIT, "scene": a.scene, "s_bound_check": {"trials": a.check,
           "max_ratio": worst}, "tol": BACKUP_TOL, "median": med, "max_M": max(r["M"] for r in rows), "rows": rows}
    dest = latest("barrier/indoor/curvature")
    dest.parent.mkdir(parents=True, exist_ok=True)
    archive_previous(dest)
    dest.write_text(json.dumps(out, indent=2))
    print(f"s'' bound on {a.check} random splats and lines: largest ratio {worst:.3f} (<= 1: holds)")
    print(f"{a.scene}, {a.points} states: median K_max {med['K_max']:.1f} 1/m, beta G^2 {med['beta_G2']:.1f} 1/m, "
          f"M {med['M']:.1f} 1/m (largest {out['max_M']:.1f}); an interval certified flat by the curvature bound "
          f"{med['w_curvature_m'] * 100:.2f} cm against {med['w_gradient_m'] * 100:.2f} cm by the gradient bound")
    print(f"wrote {dest}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
