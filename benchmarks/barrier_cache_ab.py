"""The trajectory cache of SafetyBarrier alone: evaluate along the same legs with it (cache_delta
0.03 m, the default) and without (0), in one process, alternately, `--rounds` times.

    python -m benchmarks.barrier_cache_ab [--scene indoor_500k] [--rounds 3]

Legs of benchmarks.barrier_room.walk (points 0.2-1.0 m from the nearest opaque splat) at two step
lengths: 2.5 mm (the loop at 200 Hz and 0.5 m/s) and 1 cm (benchmarks.barrier --indoor's states);
and the default filter step (SafetyFilter.step) along closed loops from each leg's start to its end,
as benchmarks.barrier_ab runs it.
CPU time of the thread (time.thread_time). Writes docs/experiments/barrier/indoor/cache_ab/latest.json.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.barrier_room import walk
from benchmarks.provenance import RUN_COMMIT, machine
from benchmarks.results import EXPERIMENTS, archive_previous
from shared.maps.scenes import make_scene
from shared.params import Params
from shared.safety.barrier import CACHE_DELTA, SafetyBarrier
from shared.safety.dynamics import DoubleIntegrator3D
from shared.safety.filter import SafetyFilter
from shared.safety.nominal import pd_double_integrator
from shared.safety.spatial_index import SpatialIndex


def _loadavg() -> str:
    return Path("/proc/loadavg").read_text().strip()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", default="indoor_500k")
    ap.add_argument("--rounds", type=int, default=3)
    a = ap.parse_args(argv)
    load0 = _loadavg()
    m = make_scene(a.scene).map
    prm = Params()
    index = SpatialIndex(m)
    out: dict = {"machine": f"{machine()}, 1 thread", "commit": RUN_COMMIT, "scene": a.scene, "rounds": a.rounds,
                 "clock": "time.thread_time (CPU time of the thread)", "loadavg_before": load0, "rows": []}
    for step, steps in ((0.0025, 400), (0.01, 100)):
        pts = walk(m, 4, steps, seed=7, step=step)
        bars = {d: SafetyBarrier.from_index(index, prm.eps, prm.beta, prm.r_v, prm.barrier_tol, cache_delta=d)
                for d in (0.0, CACHE_DELTA)}
        for b in bars.values():
            b.warm_up()
        ms: dict[float, list[float]] = {d: [] for d in bars}
        worst = 0.0
        for _ in range(a.rounds):
            for d, bar in bars.items():
                bar.forget_warm_start()
                for p in pts:
                    t = time.thread_time()
                    bar.evaluate(p)
                    ms[d].append((time.thread_time() - t) * 1e3)
        for p in pts[::10]:  # the two agree within their bounds
            v0, v1 = bars[0.0].evaluate(p), bars[CACHE_DELTA].evaluate(p)
            worst = max(worst, abs(v0.h - v1.h) / (v0.error_bound + v1.error_bound + 1e-300))
        row = {"step_m": step, "states": len(pts), "max_dh_over_bounds": worst}
        for d, name in ((0.0, "off"), (CACHE_DELTA, "on")):
            row[name] = {"p50_ms": float(np.percentile(ms[d], 50)), "p99_ms": float(np.percentile(ms[d], 99)),
                         "rebuilds_hits": list(bars[d].cache_stats)}
        row["p50_on_over_off"] = row["on"]["p50_ms"] / row["off"]["p50_ms"]
        row["p99_on_over_off"] = row["on"]["p99_ms"] / row["off"]["p99_ms"]
        out["rows"].append(row)
        print(f"step {step * 1e3:.1f} mm: evaluate p50 / p99 ms, off {row['off']['p50_ms']:.3f} / "
              f"{row['off']['p99_ms']:.3f}, on {row['on']['p50_ms']:.3f} / {row['on']['p99_ms']:.3f} "
              f"(ratios {row['p50_on_over_off']:.2f}, {row['p99_on_over_off']:.2f}); rebuilds, hits "
              f"{row['on']['rebuilds_hits']}")
    pts = walk(m, 4, 100, seed=7)
    starts, goals = pts[::100], pts[99::100]
    model = DoubleIntegrator3D()
    bars = {d: SafetyBarrier.from_index(index, prm.eps, prm.beta, prm.r_v, prm.barrier_tol, cache_delta=d)
            for d in (0.0, CACHE_DELTA)}
    step_ms: dict[float, list[float]] = {d: [] for d in bars}
    for b in bars.values():
        b.warm_up()
    for _ in range(a.rounds):
        for d, bar in bars.items():
            for x0, goal in zip(starts, goals, strict=True):
                filt = SafetyFilter(model, bar, prm)
                x = model.state_from(x0)
                for _ in range(100):
                    t = time.thread_time()
                    res = filt.step(x, pd_double_integrator(x, goal, prm))
                    step_ms[d].append((time.thread_time() - t) * 1e3)
                    x = model.step(x, res.u, 1.0 / prm.control_hz)
    fs = {name: {"p50_ms": float(np.percentile(step_ms[d], 50)), "p99_ms": float(np.percentile(step_ms[d], 99))}
          for d, name in ((0.0, "off"), (CACHE_DELTA, "on"))}
    fs["p50_on_over_off"] = fs["on"]["p50_ms"] / fs["off"]["p50_ms"]
    fs["p99_on_over_off"] = fs["on"]["p99_ms"] / fs["off"]["p99_ms"]
    out["filter_step"] = fs
    print(f"filter step p50 / p99 ms: off {fs['off']['p50_ms']:.3f} / {fs['off']['p99_ms']:.3f}, on "
          f"{fs['on']['p50_ms']:.3f} / {fs['on']['p99_ms']:.3f} (ratios {fs['p50_on_over_off']:.2f}, "
          f"{fs['p99_on_over_off']:.2f})")
    out["loadavg_after"] = _loadavg()
    dest = EXPERIMENTS / "barrier" / "indoor" / "cache_ab" / "latest.json"
    dest.parent.mkdir(parents=True, exist_ok=True)
    archive_previous(dest)
    dest.write_text(json.dumps(out, indent=2))
    print(f"loadavg before: {load0}; after: {out['loadavg_after']}")
    print(f"wrote {dest}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
