"""What the shield's flag costs the site safety service per state (issue 29, the fleet branch).

    python -m benchmarks.fleet_shield [--states 400] [--reps 6] [--out docs/experiments/fleet_shield/latest.json]

Since issue 29's fleet branch, services.fleet_safety computes `shield` ("clear" / "check") for every
state of every robot: shared.safety.backup_shield.shield_clear, with that robot's measured hold. This
times FleetSafetyService.terms_body (the drone, stonehenge, one neighbour far off) on the same states
with the flag ("new") and without it ("old": shield_clear replaced by a constant, the terms as before
the change), interleaving old and new `reps` times in one run (the order swapped each time), for two
mixes of states: "cruise" (0.25-1.5 m from a stone, 0-0.5 m/s towards it: the fleet's nominal
speeds) and "near" (0.1-0.5 m, 0-1 m/s: most states "check"). Prints and writes medians, p99 and
their ratios, the share of "check" states and the machine's load (os.getloadavg) before and after.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

import services.fleet_safety.service as fleet_service
from benchmarks.provenance import RUN_COMMIT, machine
from benchmarks.results import archive_previous, latest
from shared.maps.scenes import make_scene
from shared.safety.barrier import SafetyBarrier
from shared.safety.spatial_index import SpatialIndex

MIXES = {"cruise": (0.25, 1.5, 0.5), "near": (0.1, 0.5, 1.0)}  # (distance lo, hi [m], speed max [m/s])


def site_service() -> tuple[fleet_service.FleetSafetyService, np.ndarray]:
    """The site safety service on stonehenge (no bus: terms_body needs none), and the splats near robot height."""
    sm = make_scene("stonehenge").map
    svc = fleet_service.FleetSafetyService(fleet_service.FleetSafetyConfig(robots=("r0", "r1")), None)  # type: ignore[arg-type]
    p = svc.params
    svc.barrier = SafetyBarrier.from_index(SpatialIndex(sm), p.eps, p.beta, p.r_v, p.barrier_tol)
    svc.map_version = 1
    far = np.zeros(svc.model.n)
    far[:3] = [0.0, 0.0, 40.0]
    svc._latest["r1"] = (far, time.time() + 1e6)  # heard "now" for the whole run, too far for a pair row
    means = sm.means.astype(np.float64)
    return svc, means[(means[:, 2] > 0.5) & (means[:, 2] < 1.5)]


def states_near(level: np.ndarray, n: int, mix: tuple[float, float, float], rng: np.random.Generator) -> list:
    lo, hi, vmax = mix
    out = []
    for _ in range(n):
        d = rng.normal(size=3)
        d[2] = 0.0
        d /= np.linalg.norm(d)
        x = np.zeros(7)
        x[:3] = level[rng.integers(len(level))] + d * rng.uniform(lo, hi)
        x[3:6] = -d * rng.uniform(0.0, vmax)  # towards the splat
        out.append(x)
    return out


def time_terms(svc: fleet_service.FleetSafetyService, states: list, flag: bool) -> np.ndarray:
    real = fleet_service.shield_clear
    if not flag:
        fleet_service.shield_clear = lambda *a, **k: True  # type: ignore[assignment]
    try:
        out = []
        for k, x in enumerate(states):
            t0 = time.perf_counter()
            svc.terms_body("r0", {"stamp": k, "epoch": "bench", "x": x, "t": k * 0.02})
            out.append(time.perf_counter() - t0)
    finally:
        fleet_service.shield_clear = real
    return np.asarray(out) * 1e3


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.fleet_shield", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--states", type=int, default=400)
    ap.add_argument("--reps", type=int, default=6)
    ap.add_argument("--out", default=str(latest("fleet_shield")))
    a = ap.parse_args(argv)
    load_before = os.getloadavg()
    svc, level = site_service()
    rng = np.random.default_rng(29)
    rows: list[dict[str, Any]] = []
    for name, mix in MIXES.items():
        states = states_near(level, a.states, mix, rng)
        time_terms(svc, states, True)  # warm: kernels compiled, caches filled
        olds, news = [], []
        for rep in range(a.reps):  # interleaved, the order swapped every rep: drift and warm-up hit both
            for flag in ((False, True) if rep % 2 == 0 else (True, False)):
                (news if flag else olds).append(time_terms(svc, states, flag))
        old, new = np.concatenate(olds), np.concatenate(news)
        checks = sum(svc.terms_body("r0", {"stamp": k, "epoch": "count", "x": x})["shield"] == "check"
                     for k, x in enumerate(states))
        row = {"mix": name, "distance_m": list(mix[:2]), "speed_max": mix[2], "states": len(states),
               "check_share": checks / len(states),
               "old_median_ms": float(np.median(old)), "new_median_ms": float(np.median(new)),
               "median_ratio": float(np.median(new) / np.median(old)),
               "old_p99_ms": float(np.percentile(old, 99)), "new_p99_ms": float(np.percentile(new, 99)),
               "p99_ratio": float(np.percentile(new, 99) / np.percentile(old, 99))}
        rows.append(row)
        print(f"{name:7s} check {row['check_share']:.0%}: median {row['old_median_ms']:.3f} -> "
              f"{row['new_median_ms']:.3f} ms (x{row['median_ratio']:.2f}), p99 {row['old_p99_ms']:.3f} -> "
              f"{row['new_p99_ms']:.3f} ms (x{row['p99_ratio']:.2f})", flush=True)
    doc = {"machine": machine(), "commit": RUN_COMMIT, "method": (__doc__ or "").split("\n\n")[2],
           "load_before": list(load_before), "load_after": list(os.getloadavg()), "rows": rows}
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    archive_previous(out)
    out.write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {out} (load {load_before[0]:.2f} -> {doc['load_after'][0]:.2f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
