"""The lazy risk field against the full grid and against an earlier lazy field, in one process
(issue 32 deliverable 1).

    python -m benchmarks.planning_lazy [--n 500000] [--pairs 5] [--quick] [--baseline COMMIT] [--no-full]
        [--scene NAME] [--pad M] [--radius M] [--stem S] [--baseline-kernels]
        [--index-baseline COMMIT]
    (6M: --scene trained_6m --n 6000000 --pad 7 --no-full: that scene's start circle is outside its map)

On a `trained_100k` scene of --n splats (pos_var 0.03^2 everywhere): per start/goal pair, a
route from scratch (a new Planner: its field or grid built for the plan) with the full grid
(build_risk_grid + A*, once: the grid is the same for every pair) and with the lazy field
(shared.planning.lazyfield: only the blocks the search reads); then the replan after a pos_var
update of the ~300 splats nearest the route's middle (one view's worth): the full grid's
update_risk_grid + plan against LazyRiskField.updated + plan. Both planners must find the
same route (the same voxels: the field's values are the grid's).

--baseline COMMIT: the lazy field of shared/planning/lazyfield.py at COMMIT (loaded from
`git show` as a module of its own; with --baseline-kernels its lazy_kernels.py and its planner,
shared/planning/path.py, too; the rest of the tree is this one) is timed in the same
process on the same pairs, alternating which goes first, and must find the same routes
(`same_as_baseline`). Results: docs/experiments/planning/lazy/latest.json, with the load
(uptime) before and after.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from benchmarks.provenance import ROOT, RUN_COMMIT, machine
from benchmarks.results import archive_previous, latest, stem_path
from shared.maps.scenes import antipodal_pairs, make_scene
from shared.params import Params
from shared.planning import lazyfield
from shared.planning import path as plan_path
from shared.planning.grid import RiskGrid, update_risk_grid
from shared.planning.path import Planner, PlanOptions
from shared.safety.barrier import SafetyBarrier
from shared.safety.spatial_index import SpatialIndex

PAD = [PlanOptions().pad]  # the planners' pad around the map [m] (--pad)


def _ms(t0: float) -> float:
    return round((time.perf_counter() - t0) * 1e3, 2)


def load_baseline(commit: str, path: str = "shared/planning/lazyfield.py", kernels: bool = False) -> ModuleType:
    """`path` as it was at `commit`, as the module `<its name>_baseline` (the rest of the tree is this
    one; `kernels`: lazyfield's shared/planning/lazy_kernels.py too, as it was at `commit`)."""
    src = subprocess.run(["git", "show", f"{commit}:{path}"], cwd=ROOT, capture_output=True,
                         text=True, check=True).stdout
    if kernels and path.endswith("lazyfield.py"):
        load_baseline(commit, "shared/planning/lazy_kernels.py")
        src = src.replace("from shared.planning.lazy_kernels import", "from lazy_kernels_baseline import")
    if kernels and path.endswith("path.py"):  # the planner of `commit` on the lazy field of `commit`
        src = src.replace("from shared.planning.lazyfield import", "from lazyfield_baseline import")
    name = Path(path).stem + "_baseline"
    d = Path(tempfile.mkdtemp(prefix="planning_lazy_baseline_"))
    (d / f"{name}.py").write_text(src)
    spec = importlib.util.spec_from_file_location(name, d / f"{name}.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


PLANNERS: dict[str, ModuleType] = {}  # a lazy field module's name -> the planner module that plans on it


def use(mod: ModuleType) -> None:
    """Make the planner build its lazy fields with `mod`'s classes."""
    pm = PLANNERS.get(mod.__name__, plan_path)
    pm.LazyRiskField = mod.LazyRiskField  # type: ignore[attr-defined]
    pm.LazyFree = mod.LazyFree  # type: ignore[attr-defined]


def planner(mod: ModuleType) -> Any:
    """The Planner class that plans on `mod`'s field (--baseline-kernels: the baseline's path.py)."""
    return PLANNERS.get(mod.__name__, plan_path).Planner


def options(mod: ModuleType, **kw: Any) -> Any:
    return PLANNERS.get(mod.__name__, plan_path).PlanOptions(**kw)


def warm_up(mod: ModuleType, prm: Params) -> None:
    """numba's compilation (or its cache) before any timing."""
    use(mod)
    warm = make_scene("trained_100k", n_splats=2000)
    wm = warm.map.with_pos_var(np.full(len(warm.map), 0.03 ** 2, np.float32))  # (the timed maps' dtypes)
    wb = SafetyBarrier(wm, prm.eps, prm.beta, prm.r_v, prm.barrier_tol)
    ws, wg = antipodal_pairs(warm, 1)
    planner(mod)(wm, prm, wb, grid_source=wb.index, options=options(mod, lazy=True)).plan(ws[0], wg[0])


def scratch(mod: ModuleType, m: Any, prm: Params, barrier: SafetyBarrier, ix: SpatialIndex, box: np.ndarray,
            s: np.ndarray, g: np.ndarray) -> tuple[dict[str, Any], Any, Any]:
    use(mod)
    t = time.perf_counter()
    lazy = planner(mod)(m, prm, barrier, grid_source=ix, options=options(mod, lazy=True, pad=PAD[0]))
    lazy.grid_for(box)  # (the field: an empty cache on the box, nothing evaluated)
    pl = lazy.plan(s, g)
    row = {"scratch_ms": _ms(t)}
    f = lazy.grid
    assert isinstance(f, mod.LazyRiskField)
    row.update(blocks=f.done.size, blocks_read=f.blocks_evaluated, blocks_exact=f.blocks_exact)
    if hasattr(f, "blocks_decided"):
        row.update(blocks_decided=f.blocks_decided, voxels_made_exact=int(f.counts[1]))
    return row, pl, f


def replan(mod: ModuleType, f: Any, m: Any, pv: np.ndarray, prm: Params, barrier: SafetyBarrier, ix: SpatialIndex,
           ix1: SpatialIndex, box: np.ndarray, s: np.ndarray, g: np.ndarray) -> tuple[dict[str, Any], Any]:
    use(mod)
    t = time.perf_counter()
    f1 = f.updated(ix1, ix.var)
    lazy1 = planner(mod)(m.with_pos_var(pv), prm, barrier, grid_source=ix1,
                         options=options(mod, lazy=True, pad=PAD[0]))
    lazy1.grid_for(box)
    lazy1.set_grid(f1)
    p1 = lazy1.plan(s, g)
    return {"replan_ms": _ms(t), "update_ms": round(f1.build_ms, 2), "blocks_dropped": f1.recomputed,
            "replan_ok": p1.ok}, p1


def _same(a: Any, b: Any) -> bool:
    return bool(a.ok == b.ok and (not a.ok or np.array_equal(a.points, b.points)))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=500_000)
    ap.add_argument("--pairs", type=int, default=5)
    ap.add_argument("--quick", action="store_true", help="20K splats, 2 pairs")
    ap.add_argument("--block", type=int, default=0, help="voxels per block edge, both fields (default: each its own)")
    ap.add_argument("--no-full", action="store_true", help="skip the full grid (big maps)")
    ap.add_argument("--baseline", default="", help="commit whose lazyfield.py to time against (default: none)")
    ap.add_argument("--scene", default="trained_100k", help="the scene (make_scene name; --n splats of it)")
    ap.add_argument("--radius", type=float, default=0.0,
                    help="the start circle's radius [m] (default: the scene's; trained_6m's 22.2 m is outside its map)")
    ap.add_argument("--pad", type=float, default=PlanOptions().pad,
                    help="the planners' grid pad around the map's splats [m] (start circles outside the map)")
    ap.add_argument("--baseline-kernels", action="store_true",
                    help="--baseline's shared/planning/lazy_kernels.py and path.py (the planner) too "
                         "(default: this tree's)")
    ap.add_argument("--index-baseline", default="",
                    help="commit whose shared/safety/spatial_index.py to time the index build against, after the first "
                         "route (default: none)")
    ap.add_argument("--stem", default="", help="write docs/experiments/planning/lazy/named/<stem>.json instead")
    args = ap.parse_args(argv)
    n, pairs = (20_000, 2) if args.quick else (args.n, args.pairs)
    PAD[0] = args.pad
    if args.block:
        lazyfield.BLOCK = args.block
    prm = Params()
    variants: dict[str, ModuleType] = {"new": lazyfield}
    if args.baseline:
        variants["old"] = load_baseline(args.baseline, kernels=args.baseline_kernels)
        if args.baseline_kernels:
            PLANNERS[variants["old"].__name__] = load_baseline(args.baseline, "shared/planning/path.py", kernels=True)
        if args.block:
            setattr(variants["old"], "BLOCK", args.block)  # noqa: B010
    for mod in variants.values():
        warm_up(mod, prm)
    load_before = os.getloadavg()
    t0 = time.perf_counter()
    scene = make_scene(args.scene, n_splats=n)
    if args.radius > 0:
        scene = dataclasses.replace(scene, start_radius=args.radius)
    m = scene.map.with_pos_var(np.full(len(scene.map), 0.03 ** 2, np.float32))
    scene_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for a in (m.means, m.quats, m.log_scales, m.pos_var):  # the map's pages read in (a map that has arrived)
        np.asarray(a).sum()
    touch_s = time.perf_counter() - t0
    starts, goals = antipodal_pairs(scene, pairs)
    # the first route on the map: the index, the barrier, then the field + search of the first pair, cold
    t0 = time.perf_counter()
    ix = SpatialIndex(m)
    index_s = time.perf_counter() - t0
    barrier = SafetyBarrier.from_index(ix, prm.eps, prm.beta, prm.r_v, prm.barrier_tol)
    barrier_s = time.perf_counter() - t0 - index_s
    first: dict[str, Any] = {}
    for mod in variants.values():  # (the first: timed as the first route; then the update path, untimed)
        tries = 0
        for s0, g0 in zip(starts, goals, strict=True):  # (a pair whose goal is in an obstacle fails in ms)
            r0, pl0, f0 = scratch(mod, m, prm, barrier, ix, np.concatenate([starts, goals]), s0, g0)
            tries += 1
            if pl0.ok:
                break
        if not first:
            first = {"index_s": round(index_s, 3), "barrier_s": round(barrier_s, 3),
                     "field_and_search_s": round(r0["scratch_ms"] / 1e3, 3), "ok": pl0.ok, "pairs_tried": tries,
                     "first_route_s": round(time.perf_counter() - t0, 3)}
            print("first route", first, flush=True)
        if pl0.ok and m.pos_var is not None:
            pv0 = m.pos_var.copy()
            pv0[:10] *= 2.0  # (a change: the drop kernel runs)
            replan(mod, f0, m, pv0, prm, barrier, ix, ix.with_pos_var(pv0), np.concatenate([starts, goals]), s0, g0)
    if args.index_baseline:  # the old build on the same map, after ours (its pages are in either way)
        old_ix = load_baseline(args.index_baseline, "shared/safety/spatial_index.py")
        t0 = time.perf_counter()
        ix_old = old_ix.SpatialIndex(m)
        first["old_index_s"] = round(time.perf_counter() - t0, 3)
        first["index_ratio_new_over_old"] = round(index_s / first["old_index_s"], 3)
        first["old_index_same_structure"] = all(np.array_equal(getattr(ix, k), getattr(ix_old, k)) for k in
                                                ("cell_start", "order", "s_geo_rows", "cls_lo", "cls_cell", "cls_dims",
                                                 "cls_off", "cls_count", "cls_smax"))
        first["old_index_data_max_abs_diff"] = float(np.abs(ix.data - ix_old.data).max())
        del ix_old
        print("old index", first, flush=True)
    use(lazyfield)
    full = None if args.no_full else Planner(m, prm, barrier, grid_source=ix, options=PlanOptions(pad=args.pad))
    box = np.concatenate([starts, goals])  # one box for every pair and both planners: the same voxels
    rows = []
    rng = np.random.default_rng(0)
    for k, (s, g) in enumerate(zip(starts, goals, strict=True)):
        row: dict[str, Any] = {"pair": k}
        order = list(variants) if k % 2 == 0 else list(variants)[::-1]  # alternate which goes first
        plans, fields = {}, {}
        for name in order:
            r, plans[name], fields[name] = scratch(variants[name], m, prm, barrier, ix, box, s, g)
            row.update({("lazy_" if name == "new" else "old_") + key: v for key, v in r.items()})
        pl = plans["new"]
        row.update(ok=pl.ok, reason=pl.reason, length_m=round(pl.length, 3), expanded=pl.expanded)
        if "old" in plans:
            row["same_as_baseline"] = _same(pl, plans["old"])
        use(lazyfield)
        if full is not None:
            t = time.perf_counter()
            full.grid_for(box)
            pf = full.plan(s, g)
            built = full.grid.build_ms if k == 0 and full.grid is not None else 0.0
            row.update(full_scratch_ms=_ms(t), full_grid_ms=round(built, 1), same_route=_same(pf, pl))
        if not pl.ok:
            rows.append(row)
            print(row, flush=True)
            continue
        mid = pl.points[len(pl.points) // 2]
        near = np.argsort(np.linalg.norm(m.means - mid, axis=1))[:300]
        assert m.pos_var is not None
        pv = m.pos_var.copy()
        pv[near] = rng.uniform(0.0, 0.15, len(near)) ** 2
        ix1 = ix.with_pos_var(pv)
        s1 = pl.points[len(pl.points) // 4]
        replans = {}
        for name in order:
            r, replans[name] = replan(variants[name], fields[name], m, pv, prm, barrier, ix, ix1, box, s1, g)
            row.update({("lazy_" if name == "new" else "old_") + key: v for key, v in r.items()})
        if "old" in replans:
            row["same_replan_as_baseline"] = _same(replans["new"], replans["old"])
        use(lazyfield)
        if full is not None and isinstance(full.grid, RiskGrid):
            t = time.perf_counter()
            g1 = update_risk_grid(full.grid, ix1, ix.var)
            full1 = Planner(m.with_pos_var(pv), prm, barrier, grid_source=ix1, options=PlanOptions(pad=args.pad))
            full1.set_grid(g1)  # (the updated grid: no build)
            q1 = full1.plan(s1, g)
            row.update(full_replan_ms=_ms(t), full_update_ms=round(g1.build_ms, 1),
                       same_replan=_same(q1, replans["new"]))
        rows.append(row)
        print(row, flush=True)

    def med(key: str) -> float | None:
        v = [r[key] for r in rows if key in r and r.get("ok", True)]
        return float(np.median(v)) if v else None

    keys = ("lazy_scratch_ms", "old_scratch_ms", "full_scratch_ms", "lazy_replan_ms", "old_replan_ms", "full_replan_ms")
    summary: dict[str, Any] = {k: med(k) for k in keys if med(k) is not None}
    for what in ("scratch", "replan"):
        ratios = [r[f"lazy_{what}_ms"] / r[f"old_{what}_ms"] for r in rows
                  if r.get("ok") and f"old_{what}_ms" in r and f"lazy_{what}_ms" in r]
        if ratios:
            summary[f"{what}_ratio_new_over_old_median"] = round(float(np.median(ratios)), 3)
    doc = {"experiment": "planning/lazy", "commit": RUN_COMMIT, "machine": machine(), "n_splats": n,
           "block": args.block or lazyfield.BLOCK,
           "baseline_block": getattr(variants.get("old"), "BLOCK", None), "scene": args.scene,
           "start_radius": scene.start_radius, "pad": args.pad,
           "pos_var": 0.03 ** 2, "baseline": args.baseline or None, "baseline_kernels": args.baseline_kernels,
           "scene_s": round(scene_s, 2), "map_touch_s": round(touch_s, 2), "index_s": round(index_s, 2),
           "first_route": first,
           "load_before": list(load_before), "load_after": list(os.getloadavg()),
           "note": "measured on a loaded 2-core machine shared with other engineers (see load_*); "
                   "first_route: SpatialIndex + SafetyBarrier.from_index + the field and search of the pairs up to "
                   "the first that has a route (pairs_tried), cold "
                   "(numba compiled; the map opened (scene_s) and its pages read (map_touch_s) before); "
                   "lazy_* the field of this tree, old_* that of --baseline's lazyfield.py, timed alternately in "
                   "one process on the same pairs; "
                   "the first full_scratch_ms includes the whole grid build (full_grid_ms), later ones reuse it; "
                   "full_replan_ms = update_risk_grid (full_update_ms) + the plan",
           "median": summary, "rows": rows}
    path = latest("planning/lazy", quick=args.quick)
    if args.stem:
        path = stem_path(path.parent, "planning/lazy", args.stem)
        path.parent.mkdir(parents=True, exist_ok=True)
    archive_previous(path)
    path.write_text(json.dumps(doc, indent=1) + "\n")
    print(json.dumps(summary), "->", path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
