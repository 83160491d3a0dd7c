"""The shield's check at x+ in one numba call (SafetyBarrier.segment_low) against its calls in turn, in one interpreter.

    python -m benchmarks.shield_ab [--scene indoor_500k] [--models double_integrator drone] [--alternations 10]

Two barriers over the same map: this tree's, and a subclass without `segment_low`, on which
backup_shield.backup_value takes sample_h_many at the segment's ends, the early test and certified_samples one
after the other (the code before). Each drives the closed loops of benchmarks.filter_ab_side (the legs of
benchmarks.barrier --indoor, 4 x 100 ticks; the drone with perception directions: filter_ab_side.drive), the two
sides alternately, `--alternations` times: both see the same phases of this machine, so the per-pair ratios measure
the change (the same code reads up to 1.6x apart between phases here, docs/experiments/barrier/README.md). Every
tick's decision is compared exactly (filter_ab.first_difference: the change must not move one). Step times are
CPU time of the thread (time.thread_time); reported: p50, p99 and mean over all alternations, and the medians of
the per-pair ratios new / old.
Writes docs/experiments/barrier/shield/ab/latest.json (or --out).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.barrier_room import walk
from benchmarks.filter_ab import first_difference
from benchmarks.filter_ab_side import drive
from benchmarks.provenance import RUN_COMMIT, loadavg, machine
from benchmarks.results import EXPERIMENTS, archive_previous
from shared.maps.scenes import make_scene
from shared.params import Params
from shared.safety.barrier import SafetyBarrier

OUT = EXPERIMENTS / "barrier" / "shield" / "ab" / "latest.json"


class Sequential(SafetyBarrier):
    """The barrier without segment_low: the shield's calls in turn, as before."""
    segment_low = None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", default="indoor_500k")
    ap.add_argument("--models", nargs="+", default=["double_integrator", "drone"])
    ap.add_argument("--alternations", type=int, default=10)
    ap.add_argument("--legs", type=int, default=4)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--out", type=Path, default=OUT)
    a = ap.parse_args(argv)
    if a.alternations < 1 or a.legs < 1 or a.steps < 2:
        ap.error("--alternations and --legs: at least 1; --steps: at least 2")
    load_before = loadavg()
    prm = Params()
    m = make_scene(a.scene).map
    legs = walk(m, a.legs, a.steps, seed=7)
    sides = {"new": SafetyBarrier(m, prm.eps, prm.beta, prm.r_v, prm.barrier_tol),
             "old": Sequential(m, prm.eps, prm.beta, prm.r_v, prm.barrier_tol)}
    for bar in sides.values():
        bar.warm_up()
    rows: list[dict[str, Any]] = []
    for name in a.models:
        runs: dict[str, list[np.ndarray]] = {"new": [], "old": []}
        identical = True
        for k in range(a.alternations):
            got = {}
            for side in (("new", "old") if k % 2 == 0 else ("old", "new")):
                got[side] = drive(sides[side], name, legs, a.steps, prm)
                runs[side].append(np.array(got[side][1]))
            identical &= first_difference(got["old"][0], got["new"][0]) is None
        row: dict[str, Any] = {"scene": a.scene, "model": name, "ticks": a.legs * a.steps,
                               "alternations": a.alternations, "decisions_identical": identical}
        for side, ts in runs.items():
            t = np.concatenate(ts)
            row[side] = {"p50_ms": float(np.percentile(t, 50)), "p99_ms": float(np.percentile(t, 99)),
                         "mean_ms": float(t.mean())}
        for stat, fn in (("p50", lambda t: np.percentile(t, 50)), ("p99", lambda t: np.percentile(t, 99)),
                         ("mean", np.mean)):
            row[f"{stat}_ratio_median"] = float(np.median([fn(n) / fn(o) for n, o in zip(runs["new"], runs["old"],
                                                                                         strict=True)]))
        rows.append(row)
    out = {"experiment": "shield_ab", "commit": RUN_COMMIT, "machine": machine(), "clock": "time.thread_time",
           "loadavg_before": load_before, "loadavg_after": loadavg(), "rows": rows}
    print("| scene | model | ticks | decisions identical | old p50 / p99 / mean ms | new | new/old p50, p99, mean "
          "(median of pairs) |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        o, n = r["old"], r["new"]
        print(f"| {r['scene']} | {r['model']} | {r['ticks']} x {r['alternations']} | "
              f"{'yes' if r['decisions_identical'] else 'NO'} | {o['p50_ms']:.3f} / {o['p99_ms']:.3f} / "
              f"{o['mean_ms']:.3f} | {n['p50_ms']:.3f} / {n['p99_ms']:.3f} / {n['mean_ms']:.3f} | "
              f"{r['p50_ratio_median']:.2f}, {r['p99_ratio_median']:.2f}, {r['mean_ratio_median']:.2f} |")
    print(f"loadavg before: {load_before}; after: {out['loadavg_after']}")
    archive_previous(a.out)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {a.out}")
    return 0 if all(r["decisions_identical"] for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
