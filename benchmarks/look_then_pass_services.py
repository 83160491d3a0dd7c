"""Look-then-pass through the services (issue 32): the test stack (tests/lookpass_stack.py: router, map
store, safety, simulator, controller and planner in subprocesses on a 7K-splat side_gap whose gap the
prior closes) flown three ways, one after the other:

    python -m benchmarks.look_then_pass_services   # -> docs/experiments/look_then_pass_services/latest.json

- off: the plain planner (python -m services.planner): the belief route, the long way;
- look: the looking planner (python -m services.planner.looking), the views fused: hold, look, through;
- look_not_fused: the looking planner, the store fusing nothing (the prediction is wrong): hold, fall back.
t_goal_s runs from the first route's arrival to the goal's end (the simulator runs in real time; the
decision's own time, cold numba caches included, is decided_s). Rows as issue 32 asks: scene,
experiment, plan_kind, reached, collisions, t_goal_s, t_goal_ratio_vs_off, plus min h_s, ticks held and
whether the robot passed the gap. Every process shares the machine's CPUs with the others: say so.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.provenance import RUN_COMMIT, machine
from benchmarks.results import archive_previous, latest
from tests.lookpass_stack import in_gap, run_look

ROWS = (("off", True, False), ("look", True, True), ("look_not_fused", False, True))


def row(name: str, fuse: bool, looking: bool) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix=f"lookpass_{name}_") as d:
        r = run_look(Path(d), fuse=fuse, looking=looking, hold_s=3.0 if not fuse else 6.0)
    plans = r["plans"]
    hs = [t["h_s"] for t in r["telemetry"] if t.get("h_s") is not None]
    kinds = [p.get("plan_kind") for p in plans]
    return {"scene": "side_gap_7k", "experiment": name, "plan_kind": kinds[0] if kinds else None,
            "plan_kinds": sorted({k for k in kinds if k}),
            "decisions": sorted({str(p.get("decision")) for p in plans}),
            "reached": r["final"] == "reached", "collisions": int(r["sim_status"]["collisions"]) + len(r["collisions"]),
            "t_goal_s": r["t_goal_s"], "decided_s": r["decided_s"], "h_s_min": min(hs) if hs else None,
            "ticks": len(hs), "held_ticks": sum(1 for t in r["telemetry"] if t.get("look_hold")),
            "through_gap": any(in_gap(np.asarray(s["x"])) for s in r["states"]), "plans": len(plans)}


def main() -> dict[str, Any]:
    doc: dict[str, Any] = {"commit": RUN_COMMIT, "machine": machine(), "load_before": os.getloadavg(), "rows": [],
                           "note": "measured while other engineers' tests loaded the 2 cores"}
    for name, fuse, looking in ROWS:
        doc["rows"].append(row(name, fuse, looking))
        r = doc["rows"][-1]
        print(f"{name:15s} {r['plan_kind']!s:15s} reached {r['reached']} collisions {r['collisions']} t_goal "
              f"{r['t_goal_s']:.1f} s decided {r['decided_s']:.1f} s h_s min {r['h_s_min']} held {r['held_ticks']} "
              f"through the gap {r['through_gap']}", flush=True)
    off = doc["rows"][0]["t_goal_s"] if doc["rows"][0]["reached"] else None
    for r in doc["rows"]:
        r["t_goal_ratio_vs_off"] = r["t_goal_s"] / off if off and r["reached"] else None
    doc["load_after"] = os.getloadavg()
    out = latest("look_then_pass_services")
    out.parent.mkdir(parents=True, exist_ok=True)
    archive_previous(out)
    out.write_text(json.dumps(doc, indent=1, default=float))
    print(f"wrote {out}; ratios vs off: {[r['t_goal_ratio_vs_off'] for r in doc['rows']]}")
    return doc


if __name__ == "__main__":
    main()
