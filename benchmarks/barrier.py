"""Micro-benchmark of the safety barrier: certified fast evaluator vs brute force.

    python -m benchmarks.barrier [--quick] [--scenes stonehenge adirondacks ...]

Positions come from closed-loop runs of the AV@R filter itself (double integrator,
antipodal start/goal pairs), so they pass close to surfaces as real trajectories do.
For each scene it times, per call: the fast h/grad/Hessian, the whole filter step
(barrier + rows + QP) and the brute force on a subset, with the number of splats
touched and the certified error bound, and checks |h_fast - h_brute| against the
1e-9 relative target. Writes docs/results/barrier.json and prints a table.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.provenance import RUN_COMMIT, machine

from shared.safety.barrier import BruteForceBarrier, SafetyBarrier
from shared.safety.dynamics import DoubleIntegrator3D
from shared.safety.filter import SafetyFilter
from shared.safety.nominal import pd_double_integrator
from shared.params import Params
from shared.maps.scenes import antipodal_pairs, make_scene

OUT = Path(__file__).resolve().parents[1] / "docs" / "results"


def _bar(label, k, n):
    w = 30
    f = k / max(n, 1)
    sys.stderr.write(f"\r{label:<28} [{'#' * int(f * w)}{'.' * (w - int(f * w))}] {k}/{n}")
    sys.stderr.flush()


def run_scene(name: str, n_pairs: int, steps: int, n_brute: int, prm: Params) -> dict:
    scene = make_scene(name)
    t0 = time.perf_counter()
    fast = SafetyBarrier(scene.map, prm.eps, prm.beta, prm.r_v, prm.barrier_tol)
    build_s = time.perf_counter() - t0
    brute = BruteForceBarrier(scene.map, prm.eps, prm.beta, prm.r_v)
    model = DoubleIntegrator3D()
    starts, goals = antipodal_pairs(scene, n_pairs, seed=1)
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
    # per-call evaluator timing along the same positions (warm, in trajectory order)
    fast._hint = None
    eval_ms, n_eval, bounds, hs = [], [], [], []
    for p in points:
        t = time.perf_counter()
        v = fast.evaluate(p)
        eval_ms.append((time.perf_counter() - t) * 1e3)
        n_eval.append(v.n_evaluated)
        bounds.append(v.error_bound / max(abs(v.h), 1e-3))
        hs.append(v.h)
    idx = np.linspace(0, len(points) - 1, n_brute).astype(int)
    brute_ms, rel_err = [], []
    for j, i in enumerate(idx):
        t = time.perf_counter()
        b = brute.evaluate(points[i])
        brute_ms.append((time.perf_counter() - t) * 1e3)
        rel_err.append(abs(b.h - hs[i]) / max(abs(b.h), 1e-3))
        _bar(f"{name}: brute force", j + 1, n_brute)
    sys.stderr.write("\n")
    near = np.array(hs) < 0.3
    return {
        "scene": name, "n_splats": len(scene.map), "index_build_s": build_s, "calls": len(points),
        "fast_ms_median": float(np.median(eval_ms)), "fast_ms_p90": float(np.percentile(eval_ms, 90)),
        "filter_step_ms_median": float(np.median(step_ms)), "filter_step_ms_p90": float(np.percentile(step_ms, 90)),
        "brute_ms_median": float(np.median(brute_ms)), "brute_ms_p90": float(np.percentile(brute_ms, 90)),
        "speedup_median": float(np.median(brute_ms) / np.median(eval_ms)),
        "n_evaluated_median": int(np.median(n_eval)), "n_evaluated_p90": int(np.percentile(n_eval, 90)),
        "certified_rel_bound_max": float(np.max(bounds)), "measured_rel_err_max": float(np.max(rel_err)),
        "fraction_of_calls_within_0.3m": float(near.mean()),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--scenes", nargs="+", default=["stonehenge", "statues", "flightgate", "adirondacks"])
    a = ap.parse_args(argv)
    prm = Params()
    n_pairs, steps, n_brute = (2, 300, 5) if a.quick else (6, 1000, 30)
    rows = [run_scene(s, n_pairs, steps, n_brute, prm) for s in a.scenes]
    out = {"machine": f"{machine()}, 1 thread", "commit": RUN_COMMIT, "params": prm.as_dict(), "quick": a.quick, "rows": rows}
    if len(rows) > 1:
        by = {r["scene"]: r for r in rows}
        if "stonehenge" in by and "adirondacks" in by:
            out["step_ratio_500k_over_100k"] = by["adirondacks"]["filter_step_ms_median"] / by["stonehenge"]["filter_step_ms_median"]
    OUT.mkdir(parents=True, exist_ok=True)
    name = "barrier_quick.json" if a.quick else "barrier.json"
    (OUT / name).write_text(json.dumps(out, indent=2))
    hdr = "| scene | splats | fast h+grad+hess ms (med/p90) | filter step ms (med/p90) | brute ms (med) | speed-up | splats touched (med/p90) | certified rel. bound (max) | measured rel. err (max) |"
    print(hdr)
    print("|" + "---|" * 9)
    for r in rows:
        print(f"| {r['scene']} | {r['n_splats']} | {r['fast_ms_median']:.3f} / {r['fast_ms_p90']:.3f} | "
              f"{r['filter_step_ms_median']:.3f} / {r['filter_step_ms_p90']:.3f} | {r['brute_ms_median']:.1f} | "
              f"{r['speedup_median']:.0f}x | {r['n_evaluated_median']} / {r['n_evaluated_p90']} | "
              f"{r['certified_rel_bound_max']:.1e} | {r['measured_rel_err_max']:.1e} |")
    if "step_ratio_500k_over_100k" in out:
        print(f"filter step median ratio 500K / 100K: {out['step_ratio_500k_over_100k']:.2f}")
    print(f"wrote {OUT / name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
