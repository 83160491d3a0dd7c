"""Micro-benchmark of the safety barrier: certified fast evaluator vs brute force.

    python -m benchmarks.barrier [--quick] [--scenes donut donut_tiled trained_100k ...] [--betas 20 50]
    python -m benchmarks.barrier --indoor [--quick] [--baseline REV]   # surrounded: old vs new

Positions come from closed-loop runs of the AV@R filter itself (double integrator,
antipodal start/goal pairs, the default Params: eps 0.75, beta 50), so they pass close to
surfaces as real trajectories do. For each scene the size-class index is built once
(build time and the bytes of its arrays are recorded); then for each beta a barrier over
that index times, per call along the same positions in trajectory order (warm start):
the fast h/grad/Hessian, the number of splats touched (n_evaluated) and the certified
bound; the brute force runs on an evenly spaced subset, and |h_fast - h_brute| is checked
against the bound. Also the whole filter step (barrier + rows + QP) at the default beta.
Writes docs/experiments/barrier/latest.json (quick/latest.json with --quick) and prints a table.

`--indoor`: the robot inside the scan (issue 31). Scenes: the surrounded room of
benchmarks.barrier_room at 100K, 500K and 2M splats (`room_*`) and the catalogue's `indoor_*`
stand-ins where they exist; states: 1 cm steps along legs between points 0.2-1.0 m from the
nearest opaque splat ("within 1 m of a surface", `states_near`), and closed loops of the filter
from leg start to leg end. Old and new run in separate interpreters on the same points
(benchmarks/barrier_ab.py; the old one in a git worktree of `--baseline`, default the commit
before issue 31's barrier), alternately, `--rounds` times; the times are CPU time of the thread
(time.thread_time). Each percentile is over every round's times pooled; `*_p99_state_min` is the p99 over
states of each state's least time over the rounds (every round does the same work on the same states, so
what the rounds differ by is the machine: on this VM the pooled p99 of one code moved by 40% from round to
round in stop 48). Writes docs/experiments/barrier/indoor/latest.json.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.provenance import RUN_COMMIT, loadavg, machine
from benchmarks.results import archive_previous, latest

from shared.safety.barrier import BruteForceBarrier, SafetyBarrier
from shared.safety.spatial_index import SpatialIndex
from shared.safety.dynamics import DoubleIntegrator3D
from shared.safety.filter import SafetyFilter
from shared.safety.nominal import pd_double_integrator
from shared.params import Params
from shared.maps.scenes import antipodal_pairs, make_scene
from benchmarks.barrier_room import room_map, walk
from benchmarks.provenance import ROOT
from benchmarks.results import EXPERIMENTS

DEFAULT_SCENES = ["donut", "donut_tiled", "trained_100k", "trained_500k", "trained_1m", "trained_2m",
                  "stonehenge", "adirondacks"]


def _bar(label, k, n):
    w = 30
    f = k / max(n, 1)
    sys.stderr.write(f"\r{label:<28} [{'#' * int(f * w)}{'.' * (w - int(f * w))}] {k}/{n}")
    sys.stderr.flush()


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
        fast.forget_warm_start()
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


BASELINE_REV = "1e266a1"  # the commit before issue 31's barrier (the cost of a surrounded state)
INDOOR_ROOMS = {"room_100k": 100_000, "room_500k": 500_000, "room_2m": 2_000_000}
INDOOR_CATALOGUE = ["indoor_100k", "indoor_500k", "indoor_2m"]


def _indoor_map(name: str):
    if name in INDOOR_ROOMS:
        return room_map(INDOOR_ROOMS[name])
    return make_scene(name).map


def _pct(a, q) -> float:
    return float(np.percentile(np.asarray(a, dtype=np.float64), q))


def _side(root: Path, case: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(root), NUMBA_NUM_THREADS="1")
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "barrier_ab.py"), str(case)], cwd=root, env=env,
                       capture_output=True, text=True, timeout=3600)
    if r.returncode != 0:
        raise RuntimeError(f"barrier_ab in {root} failed:\n{r.stderr[-3000:]}")
    out = json.loads(r.stdout.strip().splitlines()[-1])
    if not out["shared"].startswith(str(root)):
        raise RuntimeError(f"barrier_ab in {root} imported {out['shared']}")
    return out


def run_indoor(a, prm: Params) -> int:
    """Old vs new on surrounded states (see the module docstring)."""
    legs, steps = (4, 100) if a.quick else (12, 150)
    names = list(INDOOR_ROOMS) if not a.quick else ["room_100k", "room_500k"]
    for n in INDOOR_CATALOGUE:
        try:
            make_scene(n)
        except (KeyError, ValueError):
            continue
        names.append(n)
    load_before = loadavg()
    tmp = Path(tempfile.mkdtemp(prefix="barrier_indoor_"))
    old_root = tmp / "baseline"
    subprocess.run(["git", "worktree", "add", "--detach", str(old_root), a.baseline], cwd=ROOT, check=True,
                   capture_output=True)
    rows = []
    try:
        for name in names:
            m = _indoor_map(name)
            pts = walk(m, legs, steps, seed=7)
            starts, goals = pts[::steps], pts[steps - 1::steps]
            case = tmp / f"{name}.npz"
            np.savez(case, means=m.means, quats=m.quats, log_scales=m.log_scales, opacity_logits=m.opacity_logits,
                     points=pts, starts=starts, goals=goals, steps=steps, eps=prm.eps, beta=prm.beta, r_v=prm.r_v,
                     tol=prm.barrier_tol)
            del m
            runs: dict[str, list[dict]] = {"old": [], "new": []}
            for _ in range(a.rounds):
                for side, root in (("old", old_root), ("new", ROOT)):
                    runs[side].append(_side(root, case))
                    _bar(f"{name}: {side}", sum(map(len, runs.values())), 2 * a.rounds)
            row: dict = {"scene": name, "n_splats": int(len(np.load(case)["means"])), "states": len(pts)}
            for side, rs in runs.items():
                ev = [t for r in rs for t in r["eval_ms"]]
                st = [t for r in rs for t in r["step_ms"]]
                row[side] = {"eval_ms_p50": _pct(ev, 50), "eval_ms_p99": _pct(ev, 99),
                             "step_ms_p50": _pct(st, 50), "step_ms_p99": _pct(st, 99),
                             # each state's least time over the rounds (the same states and work in every
                             # round), then the p99 over states: the code's own tail, without the rounds' noise
                             "eval_ms_p99_state_min": _pct(np.min([r["eval_ms"] for r in rs], axis=0), 99),
                             "step_ms_p99_state_min": _pct(np.min([r["step_ms"] for r in rs], axis=0), 99),
                             "n_evaluated_p50": _pct(rs[0]["n_evaluated"], 50),
                             "n_evaluated_p99": _pct(rs[0]["n_evaluated"], 99),
                             # the backup row's samples a step (its h evaluations: shared.safety.cbf)
                             "backup_samples_mean": float(np.mean(rs[0].get("backup_samples", [np.nan]))),
                             "backup_samples_p99": _pct(rs[0].get("backup_samples", [np.nan]), 99),
                             "index_build_s": float(np.median([r["index_build_s"] for r in rs]))}
            h_old, h_new = np.array(runs["old"][0]["h"]), np.array(runs["new"][0]["h"])
            row["max_rel_h_difference"] = float(np.max(np.abs(h_old - h_new) / np.maximum(np.abs(h_old), 1e-3)))
            row["eval_p50_new_over_old"] = row["new"]["eval_ms_p50"] / row["old"]["eval_ms_p50"]
            row["eval_p99_new_over_old"] = row["new"]["eval_ms_p99"] / row["old"]["eval_ms_p99"]
            row["step_p50_new_over_old"] = row["new"]["step_ms_p50"] / row["old"]["step_ms_p50"]
            row["step_p99_new_over_old"] = row["new"]["step_ms_p99"] / row["old"]["step_ms_p99"]
            row["step_p99_state_min_new_over_old"] = (row["new"]["step_ms_p99_state_min"]
                                                      / row["old"]["step_ms_p99_state_min"])
            rows.append(row)
            sys.stderr.write("\n")
    finally:
        subprocess.run(["git", "worktree", "remove", "--force", str(old_root)], cwd=ROOT, capture_output=True)
    out = {"machine": f"{machine()}, 1 thread", "commit": RUN_COMMIT, "baseline": a.baseline, "quick": a.quick,
           "params": prm.as_dict(), "rounds": a.rounds, "loadavg_before": load_before, "loadavg_after": loadavg(),
           "clock": "time.thread_time (CPU time of the thread)", "rows": rows}
    by = {r["scene"]: r for r in rows}
    for pre in ("room", "indoor"):
        if f"{pre}_2m" in by and f"{pre}_100k" in by:
            for side in ("old", "new"):
                out[f"{pre}_{side}_eval_p50_2m_over_100k"] = (by[f"{pre}_2m"][side]["eval_ms_p50"]
                                                              / by[f"{pre}_100k"][side]["eval_ms_p50"])
                out[f"{pre}_{side}_eval_p99_2m_over_100k"] = (by[f"{pre}_2m"][side]["eval_ms_p99"]
                                                              / by[f"{pre}_100k"][side]["eval_ms_p99"])
    dest = EXPERIMENTS / "barrier" / "indoor" / ("quick" if a.quick else "") / "latest.json"
    archive_previous(dest)
    dest.write_text(json.dumps(out, indent=2))
    print("| scene | splats | evaluate ms p50 / p99, old | new | new/old p50, p99 | splats touched p50 old / new "
          "| filter step ms p50 / p99, old | new |")
    print("|" + "---|" * 8)
    for r in rows:
        o, n = r["old"], r["new"]
        print(f"| {r['scene']} | {r['n_splats']:,} | {o['eval_ms_p50']:.3f} / {o['eval_ms_p99']:.3f} | "
              f"{n['eval_ms_p50']:.3f} / {n['eval_ms_p99']:.3f} | {r['eval_p50_new_over_old']:.2f}, "
              f"{r['eval_p99_new_over_old']:.2f} | {o['n_evaluated_p50']:,.0f} / {n['n_evaluated_p50']:,.0f} | "
              f"{o['step_ms_p50']:.3f} / {o['step_ms_p99']:.3f} | {n['step_ms_p50']:.3f} / {n['step_ms_p99']:.3f} |")
    print("| scene | filter step new/old p50, p99 | backup samples a step, mean / p99: old | new "
          "| p99 of each state's least time over the rounds: evaluate old / new, step old / new (new/old) |")
    print("|" + "---|" * 5)
    for r in rows:
        o, n = r["old"], r["new"]
        print(f"| {r['scene']} | {r['step_p50_new_over_old']:.2f}, {r['step_p99_new_over_old']:.2f} | "
              f"{o['backup_samples_mean']:.2f} / {o['backup_samples_p99']:.0f} | "
              f"{n['backup_samples_mean']:.2f} / {n['backup_samples_p99']:.0f} | "
              f"{o['eval_ms_p99_state_min']:.3f} / {n['eval_ms_p99_state_min']:.3f}, "
              f"{o['step_ms_p99_state_min']:.3f} / {n['step_ms_p99_state_min']:.3f} "
              f"({r['step_p99_state_min_new_over_old']:.2f}) |")
    for k, v in out.items():
        if "_over_100k" in k:
            print(f"{k}: {v:.2f}")
    print(f"loadavg before: {load_before}; after: {out['loadavg_after']}")
    print(f"wrote {dest}")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer positions and brute-force calls (< 2 min)")
    ap.add_argument("--indoor", action="store_true", help="surrounded states, old vs new (see above)")
    ap.add_argument("--baseline", default=BASELINE_REV, help="the old side of --indoor (a git revision)")
    ap.add_argument("--rounds", type=int, default=2, help="--indoor: old/new runs, alternately")
    ap.add_argument("--scenes", nargs="+", default=DEFAULT_SCENES)
    ap.add_argument("--betas", nargs="+", type=float, default=[20.0, 50.0])
    a = ap.parse_args(argv)
    prm = Params()
    if a.indoor:
        return run_indoor(a, prm)
    n_pairs, steps, n_brute = (1, 150, 2) if a.quick else (4, 600, 12)
    load_before = loadavg()
    rows = []
    for s in a.scenes:
        rows += run_scene(s, n_pairs, steps, n_brute, a.betas, prm)
    out = {"machine": f"{machine()}, 1 thread", "commit": RUN_COMMIT, "params": prm.as_dict(), "quick": a.quick,
           "numba_threads": os.environ.get("NUMBA_NUM_THREADS", "default (kernels are serial)"),
           "loadavg_before": load_before, "loadavg_after": loadavg(), "rows": rows}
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
