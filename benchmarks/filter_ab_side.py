"""One side of benchmarks.filter_ab, run in its own interpreter (the old side in a git worktree of the
baseline, through PYTHONPATH): the filter's decisions and its step times along closed loops.

    python benchmarks/filter_ab_side.py SCENE LEGS STEPS MODEL [MODEL ...]   # prints one JSON object

It uses only what both sides have: make_scene, SafetyBarrier(map, eps, beta, r_v, tol), warm_up,
SafetyFilter.step, nominal_input, Directions (perception_rows, or cbf before 53fb283), and
benchmarks.barrier_room.walk for the legs (the legs of benchmarks.barrier --indoor: 1 cm steps
between points 0.2-1.0 m from the nearest opaque splat, seed 7). Per leg a new filter drives the
model from the leg's start to its end; the drone and the unicycle get perception directions that
turn with the tick (their QP has soft rows). Times
are CPU time of the thread (time.thread_time).
"""

from __future__ import annotations

import json
import math
import sys
import time
from typing import Any

import numpy as np

import shared
from benchmarks.barrier_room import walk
from shared.maps.scenes import make_scene
from shared.params import Params
from shared.safety.barrier import SafetyBarrier
from shared.safety.dynamics import make_model, nominal_input
from shared.safety.filter import FilterResult, SafetyFilter

try:
    from shared.safety.perception_rows import Directions
except ImportError:  # a baseline from before 53fb283, where the perception rows were in cbf
    from shared.safety.cbf import Directions  # type: ignore[attr-defined,no-redef]


def _floats(a: Any) -> list[float]:
    return [float(v) for v in np.asarray(a, dtype=np.float64).ravel()]


def decision(res: FilterResult) -> dict[str, Any]:
    """What the filter decided at one tick: its input, status, mode and rows, the QP's multipliers."""
    i, q = res.info, res.info["qp"]
    rows = {k: None if i[k] is None else [*_floats(i[k].A), float(i[k].b)] for k in ("row_s", "row_pi", "row_eta")}
    return {"u": _floats(res.u), "status": res.status, "mode": i["safety_mode"], "h": float(res.h),
            "psi1": float(i["psi1"]), "h_bk": float(i["h_bk"]), "samples": int(i["backup_samples"]),
            "rows": int(i["backup_rows"]), "shielded": bool(i["shielded"]), "checks": int(i["shield_checks"]),
            **rows, "lambda_s": float(q.lambda_s), "lambda_hard": _floats(q.lambda_hard),
            "mu": _floats(q.mu_plus) + _floats(q.mu_minus), "delta": [float(q.delta_pi), float(q.delta_eta)]}


def drive(bar: SafetyBarrier, name: str, legs: np.ndarray, steps: int,
          prm: Params) -> tuple[list[dict[str, Any]], list[float]]:
    """(every tick's decision, its step ms) along the legs (`walk`'s points, `steps` a leg), a new filter per leg
    driving model `name` from the leg's start to its end; a model with a heading gets perception directions that
    turn with the tick (its QP has soft rows)."""
    starts, goals = legs[::steps], legs[steps - 1::steps]
    decisions, step_ms = [], []
    for leg, (a, b) in enumerate(zip(starts, goals, strict=True)):
        model = make_model(name, height=float(a[2]))
        filt = SafetyFilter(model, bar, prm)
        x = model.state_from(a, 0.3)
        for k in range(steps):
            u_ref = nominal_input(model, x, b, prm)
            dirs = None
            if model.heading(x) is not None:
                th = 0.05 * k + leg
                dirs = Directions(np.array([math.cos(th), math.sin(th), 0.0]),
                                  np.array([math.cos(th + 1.0), math.sin(th + 1.0), 0.0]), 0.5, 2.0)
            t = time.thread_time()
            res = filt.step(x, u_ref, dirs)
            step_ms.append((time.thread_time() - t) * 1e3)
            decisions.append(decision(res))
            x = model.step(x, res.u, 1.0 / prm.control_hz)
    return decisions, step_ms


def main(argv: list[str]) -> int:
    scene, legs, steps, models = argv[0], int(argv[1]), int(argv[2]), argv[3:]
    prm = Params()
    m = make_scene(scene).map
    bar = SafetyBarrier(m, prm.eps, prm.beta, prm.r_v, prm.barrier_tol)
    bar.warm_up()
    pts = walk(m, legs, steps, seed=7)
    out: dict[str, Any] = {"shared": str(shared.__file__), "models": {}}
    for name in models:
        decisions, step_ms = drive(bar, name, pts, steps, prm)
        out["models"][name] = {"decisions": decisions, "step_ms": step_ms}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
