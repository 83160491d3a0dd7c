"""Micro-benchmark of the safety barrier: certified fast evaluator vs brute force.

    python -m benchmarks.barrier [--quick] [--scenes donut donut_tiled trained_100k ...] [--betas 20 50]

Positions come from closed-loop runs of the AV@R filter itself (double integrator,
antipodal start/goal pairs, the default Params: eps 0.75, beta 50), so they pass close to
surfaces as real trajectories do. For each scene the size-class index is built once
(build time and the bytes of its arrays are recorded); then for each beta a barrier over
that index times, per call along the same positions in trajectory order (warm start):
the fast h/grad/Hessian, the number of splats touched (n_evaluated) and the certified
bound; the brute force runs on an evenly spaced subset, and |h_fast - h_brute| is checked
against the bound. Also the whole filter step (barrier + rows + QP) at the default beta.
Writes docs/experiments/barrier/latest.json (quick/latest.json with --quick) and prints a table.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.provenance import RUN_COMMIT, machine
from benchmarks.results import archive_previous, latest

from shared.safety.barrier import BruteForceBarrier, SafetyBarrier
from shared.safety.spatial_index import SpatialIndex
from shared.safety.dynamics import DoubleIntegrator3D
from shared.safety.filter import SafetyFilter
from shared.safety.nominal import pd_double_integrator
from shared.params import Params
from shared.maps.scenes import antipodal_pairs, make_scene

DEFAULT_SCENES = ["donut", "donut_tiled", "trained_100k", "trained_500k", "trained_1m", "trained_2m",
                  "stonehenge", "adirondacks"]


def _bar(label, k, n):
    w = 30
    f = k / max(n, 1)
    sys.stderr.write(f"\r{label:<28} [{'#' * int(f * w)}{'.' * (w - int(f * w))}] {k}/{n}")
    sys.stderr.flush()


def _loadavg() -> str:
    try:
        return Path("/proc/loadavg").read_text().strip()
    except OSError:
        return "n/a"


def run_scene(name: str, n_pairs: int, steps: int, n_brute: int, betas, prm: Params) -> list[dict]:
    t0 = time.perf_counter()
    scene = make_scene(name)
    scene_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    index = SpatialIndex(scene.map)
    build_s = time.perf_counter() - t0
    model = DoubleIntegrator3D()
    starts, goals = antipodal_pairs(scene, n_pairs, seed=1)
    fast = SafetyBarrier.from_index(index, prm.eps, prm.beta, prm.r_v, prm.barrier_tol)
    step_ms, points = [], []
    for i in range(n_pairs):
        filt = SafetyFilter(model, fast, prm)
        x = model.state_from(starts[i])
        for k in range(steps):
            res = filt.step(x, pd_double_integrator(x, goals[i], prm))
            step_ms.append(res.step_ms)
            points.append(x[:3].copy())
            x = model.step(x, res.u, 1.0 / prm.control_hz)
            if k % 50 == 0:
                _bar(f"{name}: trajectories", i * steps + k, n_pairs * steps)
    points = np.array(points)
    rows = []
    for beta in betas:
        fast = SafetyBarrier.from_index(index, prm.eps, beta, prm.r_v, prm.barrier_tol)
        brute = BruteForceBarrier(scene.map, prm.eps, beta, prm.r_v)
        fast.evaluate(points[0])  # compile / warm the caches
        fast._hint = None
        eval_ms, n_eval, bounds, hs = [], [], [], []
        for p in points:
            t = time.perf_counter()
            v = fast.evaluate(p)
            eval_ms.append((time.perf_counter() - t) * 1e3)
            n_eval.append(v.n_evaluated)
            bounds.append(v.error_bound / max(abs(v.h), 1e-3))
            hs.append((v.h, v.error_bound))
        idx = np.linspace(0, len(points) - 1, n_brute).astype(int)
        brute_ms, rel_err, within = [], [], True
        for j, i in enumerate(idx):
            t = time.perf_counter()
            b = brute.evaluate(points[i])
            brute_ms.append((time.perf_counter() - t) * 1e3)
            err = abs(b.h - hs[i][0])
            within &= err <= hs[i][1] + 1e-13 * max(1.0, abs(b.h))
            rel_err.append(err / max(abs(b.h), 1e-3))
            _bar(f"{name} beta {beta:g}: brute", j + 1, n_brute)
        t = time.perf_counter()
        fast.risk_min(points)
        risk_min_us = (time.perf_counter() - t) * 1e6 / len(points)
        rows.append({
            "scene": name, "beta": beta, "eps": prm.eps, "n_splats": len(scene.map), "scene_build_s": scene_s,
            "index_build_s": build_s, "index_bytes": index.nbytes, "index_classes": index.n_classes,
            "calls": len(points),
            "fast_ms_median": float(np.median(eval_ms)), "fast_ms_p90": float(np.percentile(eval_ms, 90)),
            "brute_ms_median": float(np.median(brute_ms)), "brute_ms_p90": float(np.percentile(brute_ms, 90)),
            "speedup_median": float(np.median(brute_ms) / np.median(eval_ms)),
            "n_evaluated_median": int(np.median(n_eval)), "n_evaluated_p90": int(np.percentile(n_eval, 90)),
            "certified_rel_bound_max": float(np.max(bounds)), "measured_rel_err_max": float(np.max(rel_err)),
            "error_within_certified_bound": bool(within),
            "risk_min_us_per_point": risk_min_us,
            "filter_step_ms_median": float(np.median(step_ms)) if beta == prm.beta else None,
            "filter_step_ms_p90": float(np.percentile(step_ms, 90)) if beta == prm.beta else None,
            "fraction_of_calls_within_0.3m": float(np.mean(np.array([h for h, _ in hs]) < 0.3)),
        })
    sys.stderr.write("\n")
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer positions and brute-force calls (< 2 min)")
    ap.add_argument("--scenes", nargs="+", default=DEFAULT_SCENES)
    ap.add_argument("--betas", nargs="+", type=float, default=[20.0, 50.0])
    a = ap.parse_args(argv)
    prm = Params()
    n_pairs, steps, n_brute = (1, 150, 2) if a.quick else (4, 600, 12)
    load_before = _loadavg()
    rows = []
    for s in a.scenes:
        rows += run_scene(s, n_pairs, steps, n_brute, a.betas, prm)
    out = {"machine": f"{machine()}, 1 thread", "commit": RUN_COMMIT, "params": prm.as_dict(), "quick": a.quick,
           "numba_threads": os.environ.get("NUMBA_NUM_THREADS", "default (kernels are serial)"),
           "loadavg_before": load_before, "loadavg_after": _loadavg(), "rows": rows}
    by = {(r["scene"], r["beta"]): r for r in rows}
    for beta in a.betas:
        if ("trained_2m", beta) in by and ("trained_100k", beta) in by:
            out[f"fast_ratio_2m_over_100k_beta{beta:g}"] = (by[("trained_2m", beta)]["fast_ms_median"]
                                                           / by[("trained_100k", beta)]["fast_ms_median"])
    dest = latest("barrier", quick=a.quick)
    archive_previous(dest)
    dest.write_text(json.dumps(out, indent=2))
    print("| scene | splats | beta | fast h+grad+hess ms (med/p90) | brute ms (med) | brute/fast | splats touched (med/p90) "
          "| index build s | index MB | certified rel. bound (max) | measured rel. err (max) | filter step ms (med) |")
    print("|" + "---|" * 12)
    for r in rows:
        step = f"{r['filter_step_ms_median']:.3f}" if r["filter_step_ms_median"] is not None else "-"
        print(f"| {r['scene']} | {r['n_splats']:,} | {r['beta']:g} | {r['fast_ms_median']:.3f} / {r['fast_ms_p90']:.3f} | "
              f"{r['brute_ms_median']:.1f} | {r['speedup_median']:.0f}x | {r['n_evaluated_median']:,} / {r['n_evaluated_p90']:,} | "
              f"{r['index_build_s']:.2f} | {r['index_bytes'] / 2**20:.1f} | {r['certified_rel_bound_max']:.1e} | "
              f"{r['measured_rel_err_max']:.1e} | {step} |")
    for k, v in out.items():
        if k.startswith("fast_ratio"):
            print(f"{k}: {v:.2f}")
    print(f"loadavg before: {load_before}; after: {out['loadavg_after']}")
    print(f"wrote {dest}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
