"""Planning benchmark: the project's planner (risk grid + A* + smoothing + exact check) against
OMPL (RRTConnect + path simplification) on the same free space, per scene.

    python -m benchmarks.planning [--quick] [--scenes stonehenge adirondacks donut] [--pairs 8]

Both use the same validity test: the risk grid's trilinear h >= h_free (h_margin + 0.10 m),
the grid built once per scene and map version (its build time is reported apart). For each
start/goal pair (the Case I pairs) it records the query time, the path length, and whether the
path passes the exact-barrier check that every plan of shared.planning must pass (h_s >=
h_margin + 0.04 m at 5 cm samples). OMPL is optional (`pip install ompl`); without it only
the project's planner is measured. Results: docs/experiments/planning/latest.json.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np

from benchmarks.provenance import RUN_COMMIT, machine
from benchmarks.results import archive_previous, latest
from shared.maps.scenes import antipodal_pairs, make_scene
from shared.params import Params
from shared.planning.path import Planner, resample
from shared.safety.barrier import SafetyBarrier

ROOT = Path(__file__).resolve().parent.parent


def ompl_plan(grid, h_free: float, start: np.ndarray, goal: np.ndarray, time_limit: float):
    from ompl import base as ob
    from ompl import geometric as og

    lo = grid.lo
    hi = grid.lo + (np.array(grid.dims) - 1) * grid.res
    space = ob.RealVectorStateSpace(3)
    bounds = ob.RealVectorBounds(3)
    for i in range(3):
        bounds.setLow(i, float(lo[i]))
        bounds.setHigh(i, float(max(hi[i], lo[i] + 1e-6)))
    space.setBounds(bounds)
    ss = og.SimpleSetup(space)

    def valid(s) -> bool:
        return bool(grid.sample(np.array([[s[0], s[1], s[2]]]))[0] >= h_free)

    ss.setStateValidityChecker(valid)
    ss.getSpaceInformation().setStateValidityCheckingResolution(0.25 * grid.res / max(float(np.max(hi - lo)), 1e-6))
    a, b = space.allocState(), space.allocState()
    for i in range(3):
        a[i], b[i] = float(start[i]), float(goal[i])
    ss.setStartAndGoalStates(a, b)
    ss.setPlanner(og.RRTConnect(ss.getSpaceInformation()))
    t0 = time.perf_counter()
    solved = ss.solve(time_limit)
    ok = bool(solved) and ss.haveExactSolutionPath()
    if ok:
        ss.simplifySolution()
    ms = (time.perf_counter() - t0) * 1e3
    if not ok:
        return None, ms
    path = ss.getSolutionPath()
    pts = np.array([[path.getState(k)[i] for i in range(3)] for k in range(path.getStateCount())])
    return pts, ms


def run_scene(name: str, n_pairs: int, time_limit: float, use_ompl: bool) -> dict:
    scene = make_scene(name)
    prm = Params(h_margin=0.04, v_max=1.0)
    barrier = SafetyBarrier(scene.map, prm.eps, prm.beta, prm.r_v, prm.barrier_tol)
    planner = Planner(scene.map, prm, barrier)
    starts, goals = antipodal_pairs(scene, n_pairs, seed=0)
    grid, grid_ms = planner.grid_for(np.concatenate([starts, goals]))
    rows = []
    for s, g in zip(starts, goals):
        plan = planner.plan(s, g)
        row = {"ours_ok": plan.ok, "ours_ms": plan.plan_ms, "ours_length": plan.length if plan.ok else None,
               "ours_expanded": plan.expanded, "straight": float(np.linalg.norm(g - s))}
        if use_ompl:
            pts, ms = ompl_plan(grid, planner.h_free, s, g, time_limit)
            row["ompl_ms"] = ms
            row["ompl_ok"] = pts is not None
            if pts is not None:
                fine = resample(pts, planner.opt.ds)
                h = np.array([barrier.h(p) for p in fine[1:]])
                row["ompl_length"] = float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())
                row["ompl_exact_check"] = bool((h >= planner.h_check).all())
                row["ompl_h_min"] = float(h.min())
        rows.append(row)
        print(f"{name}: ours {row['ours_ms']:.0f} ms {row['ours_length']}; "
              f"ompl {row.get('ompl_ms', math.nan):.0f} ms {row.get('ompl_length')}", flush=True)

    def med(key):
        v = [r[key] for r in rows if r.get(key) is not None]
        return float(np.median(v)) if v else None

    return {"scene": name, "n_splats": len(scene.map), "grid_ms": grid_ms, "grid_voxels": int(np.prod(grid.dims)),
            "pairs": len(rows), "ours_ok": sum(r["ours_ok"] for r in rows), "ours_ms_median": med("ours_ms"),
            "ours_length_median": med("ours_length"),
            "ompl_ok": sum(bool(r.get("ompl_ok")) for r in rows) if use_ompl else None,
            "ompl_ms_median": med("ompl_ms"), "ompl_length_median": med("ompl_length"),
            "ompl_exact_check_passed": sum(bool(r.get("ompl_exact_check")) for r in rows) if use_ompl else None,
            "rows": rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--scenes", nargs="+", default=["stonehenge", "adirondacks", "donut"])
    ap.add_argument("--pairs", type=int, default=8)
    ap.add_argument("--ompl-time", type=float, default=2.0, help="OMPL time limit per query [s]")
    ap.add_argument("--out", default=str(latest("planning")))
    a = ap.parse_args()
    try:
        import ompl  # noqa: F401
        use_ompl = True
    except ImportError:
        use_ompl = False
        print("ompl not installed (pip install ompl): measuring the project's planner only")
    scenes = ["tiny"] if a.quick else a.scenes
    load_before = Path("/proc/loadavg").read_text().split()[:3]
    out = [run_scene(s, 2 if a.quick else a.pairs, a.ompl_time, use_ompl) for s in scenes]
    doc = {"machine": machine(), "commit": RUN_COMMIT, "loadavg_before": load_before,
           "loadavg_after": Path("/proc/loadavg").read_text().split()[:3], "ompl": use_ompl, "scenes": out}
    if not a.quick:
        archive_previous(Path(a.out))
        Path(a.out).write_text(json.dumps(doc, indent=1))
    for r in out:
        print(f"| {r['scene']} | {r['n_splats']} | grid {r['grid_ms']:.0f} ms ({r['grid_voxels']} voxels) | "
              f"ours {r['ours_ok']}/{r['pairs']} {r['ours_ms_median']:.0f} ms {r['ours_length_median']} m | "
              f"ompl {r['ompl_ok']}/{r['pairs']} {r['ompl_ms_median']} ms {r['ompl_length_median']} m, "
              f"exact check {r['ompl_exact_check_passed']} |")


if __name__ == "__main__":
    main()
