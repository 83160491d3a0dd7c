"""Where the default filter step's time goes on a surrounded stand-in (issue 31: filter step p99 <= 0.5 ms),
and how many samples the backup row's certificate would need with tighter bounds.

    python -m benchmarks.filter_anatomy [--scene indoor_500k] [--reps 3] [--top 40] [--legs 4 --steps 100]

The closed loops of benchmarks.barrier --indoor (the double integrator, PD to the leg's end, `--legs` x
`--steps` ticks: 4 x 100 its --quick, 12 x 150 its full run; barrier_ab.py's loop), after
SafetyBarrier.warm_up, `--reps` times in this interpreter. Each phase of SafetyFilter.step is timed by
wrapping it (time.thread_time; the wrappers add ~1 us a call): `evaluate` (h_s at x: SafetyBarrier.evaluate,
or robot_evaluate, the backup form's, cbf.robot_value), `terms` (safety_terms:
the backup row, its samples and evaluations), `seg_rounds` (the certified samples: SafetyBarrier.segment_rounds,
the row's, and segment_low, the shield's ends and samples in one call), `qp` (filter_input), `shield`
(backup_shield.shield at x+), and `kernels`: every numba kernel call of the step, whatever its phase (the
rest of `total` is Python). Reported over all steps and over the slowest 2% and 1%.

The sample oracle, on the `--top` slowest steps of the last rep: along the stopping segment (201 points,
SafetyBarrier.evaluate) the largest |dh/df| and the largest concavity max(-d2h/df2), f in [0, 1]. The
certificate (shared.safety.backup_segment) proves h >= min h - tol on an interval of length w from its end
values and a bound G on |grad h_s| there: (h_a + h_b - G w) / 2, so a flat stretch needs w <= 2 tol / G.
With the true directional slope in place of G, n_slope intervals; with the true concavity M, the bound
min(h_a, h_b) - M w^2 / 8, n_curv intervals. Neither is a certificate (they are the segment's own
values, not bounds over it): they say what a certified bound of that kind could give at best.
Writes docs/experiments/barrier/indoor/anatomy/latest.json.
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

import shared.safety.backup_segment
import shared.safety.backup_shield
import shared.safety.barrier
import shared.safety.barrier_segments
import shared.safety.filter as filter_module
from benchmarks.barrier_room import walk
from benchmarks.provenance import RUN_COMMIT, loadavg, machine
from benchmarks.results import archive_previous, latest
from shared.maps.scenes import make_scene
from shared.params import Params
from shared.safety.barrier import SafetyBarrier
from shared.safety.cbf import BACKUP_TOL
from shared.safety.dynamics import DoubleIntegrator3D
from shared.safety.filter import SafetyFilter
from shared.safety.nominal import pd_double_integrator

PHASES = ["total", "evaluate", "terms", "seg_rounds", "qp", "shield", "kernels"]
# the numba kernels the step calls, where it calls them (module globals): their time is `kernels`
KERNELS = {shared.safety.barrier: ("_barrier_kernel", "_barrier_h_many", "_exact_min"),
           shared.safety.barrier_segments: ("_segment_rounds", "_segment_low"),
           shared.safety.backup_segment: ("_lower_values", "_minima"),
           shared.safety.backup_shield: ("_lower_values",)}


def _timed(fn: Callable[..., Any], acc: dict[str, float], key: str) -> Callable[..., Any]:
    def wrapped(*args: Any, **kwargs: Any) -> Any:
        t = time.thread_time()
        out = fn(*args, **kwargs)
        acc[key] += time.thread_time() - t
        acc["n_" + key] += 1
        return out
    return wrapped


def segment_oracle(bar: SafetyBarrier, x: np.ndarray, a: float, tol: float) -> dict[str, float] | None:
    """The oracle intervals of one state's stopping segment (module docstring); None at rest."""
    p, v = x[:3], x[3:6]
    s = float(np.linalg.norm(v))
    d = s * s / (2.0 * a)
    if s < 1e-9 or d < 1e-6:
        return None
    vhat = v / s
    vals = [bar.evaluate(p + f * d * vhat) for f in np.linspace(0.0, 1.0, 201)]
    slope = max(abs(float(q.grad @ vhat)) for q in vals) * d  # max |dh/df|
    concave = max(max(-float(vhat @ q.hess @ vhat) for q in vals), 0.0) * d * d  # max -d2h/df2
    return {"d_m": d, "slope": slope / d, "concavity_per_m": concave / (d * d),
            "n_slope": max(math.ceil(slope / (2.0 * tol)), 1),
            "n_curv": max(math.ceil(math.sqrt(concave / (8.0 * tol))), 1)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", default="indoor_500k")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--top", type=int, default=40)
    ap.add_argument("--legs", type=int, default=4, help="legs of the walk (benchmarks.barrier --indoor: 12)")
    ap.add_argument("--steps", type=int, default=100, help="ticks a leg (benchmarks.barrier --indoor: 150)")
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args(argv)
    load_before = loadavg()
    prm = Params()
    m = make_scene(a.scene).map
    pts = walk(m, a.legs, a.steps, seed=7)
    starts, goals = pts[::a.steps], pts[a.steps - 1::a.steps]
    bar = SafetyBarrier(m, prm.eps, prm.beta, prm.r_v, prm.barrier_tol)
    bar.warm_up()
    model = DoubleIntegrator3D()
    acc: dict[str, float] = collections.defaultdict(float)
    bar.evaluate = _timed(bar.evaluate, acc, "evaluate")  # type: ignore[method-assign]
    bar.robot_evaluate = _timed(bar.robot_evaluate, acc, "evaluate")  # type: ignore[method-assign]
    bar.segment_rounds = _timed(bar.segment_rounds, acc, "seg_rounds")  # type: ignore[method-assign]
    bar.segment_low = _timed(bar.segment_low, acc, "seg_rounds")  # type: ignore[method-assign]
    originals = {name: getattr(filter_module, name) for name in ("safety_terms", "filter_input", "shield")}
    for name, key in (("safety_terms", "terms"), ("filter_input", "qp"), ("shield", "shield")):
        setattr(filter_module, name, _timed(originals[name], acc, key))
    kernels = {(mod, name): getattr(mod, name) for mod, names in KERNELS.items() for name in names}
    for (mod, name), fn in kernels.items():
        setattr(mod, name, _timed(fn, acc, "kernels"))
    rows: list[dict[str, Any]] = []
    try:
        for rep in range(a.reps):
            for leg, (start, goal) in enumerate(zip(starts, goals, strict=True)):
                filt = SafetyFilter(model, bar, prm)
                x = model.state_from(start)
                for tick in range(a.steps):
                    acc.clear()
                    u_ref = pd_double_integrator(x, goal, prm)
                    t = time.thread_time()
                    res = filt.step(x, u_ref)
                    total = time.thread_time() - t
                    qp_extra = res.info["qp"].extra
                    rows.append({"rep": rep, "leg": leg, "tick": tick, "x": x.copy(), "total": total,
                                 "mode": res.info["safety_mode"], "n_evaluated": res.info["n_evaluated"],
                                 "qp_path": "closed_form" if qp_extra.get("closed_form") else
                                 "hard_floats" if qp_extra.get("floats") else "exact" if qp_extra.get("exact") else
                                 "other", "shield_checks": res.info["shield_checks"],
                                 "samples": res.info["backup_samples"], "shielded": res.info["shielded"],
                                 **{k: v for k, v in acc.items()}})
                    x = model.step(x, res.u, 1.0 / prm.control_hz)
    finally:
        for name, fn in originals.items():
            setattr(filter_module, name, fn)
        for (mod, name), fn in kernels.items():
            setattr(mod, name, fn)
    tot = np.array([r["total"] for r in rows]) * 1e3
    top = [r for r, t in zip(rows, tot, strict=True) if t >= np.percentile(tot, 98)]
    top1 = [r for r, t in zip(rows, tot, strict=True) if t >= np.percentile(tot, 99)]

    def summary(sel: list[dict[str, Any]]) -> dict[str, Any]:
        out: dict[str, Any] = {"steps": len(sel), "modes": dict(collections.Counter(r["mode"] for r in sel))}
        for k in PHASES:
            out[f"{k}_ms_mean"] = float(np.mean([r.get(k, 0.0) for r in sel])) * 1e3
        for k in ("evaluate", "seg_rounds"):
            out[f"{k}_calls_mean"] = float(np.mean([r.get("n_" + k, 0) for r in sel]))
        out["samples_mean"] = float(np.mean([r["samples"] for r in sel]))
        out["n_evaluated_mean"] = float(np.mean([r["n_evaluated"] for r in sel]))
        out["qp_paths"] = dict(collections.Counter(r["qp_path"] for r in sel))
        out["shield_checks_mean"] = float(np.mean([r["shield_checks"] for r in sel]))
        out["legs"] = dict(collections.Counter(int(r["leg"]) for r in sel))
        return out

    a_brake = min(prm.a_max, prm.u_max_accel)
    last = sorted((r for r in rows if r["rep"] == a.reps - 1), key=lambda r: -r["total"])[:a.top]
    oracle = []
    for r in last:
        o = segment_oracle(bar, r["x"], a_brake, BACKUP_TOL)
        if o is not None:
            oracle.append({"step_ms": r["total"] * 1e3, "mode": r["mode"], "samples_now": r["samples"], **o})
    out = {"machine": f"{machine()}, 1 thread", "commit": RUN_COMMIT, "scene": a.scene, "reps": a.reps,
           "legs": a.legs, "steps": a.steps,
           "clock": "time.thread_time", "loadavg_before": load_before, "loadavg_after": loadavg(),
           "step_ms_p50": float(np.percentile(tot, 50)), "step_ms_p99": float(np.percentile(tot, 99)),
           "all": summary(rows), "top_2pct": summary(top),
           "top_1pct": summary(top1), "oracle": oracle}
    dest = a.out or latest("barrier/indoor/anatomy")
    dest.parent.mkdir(parents=True, exist_ok=True)
    archive_previous(dest)
    dest.write_text(json.dumps(out, indent=2))
    print(f"{a.scene}: filter step p50 {out['step_ms_p50']:.3f} ms, p99 {out['step_ms_p99']:.3f} ms "
          f"({len(rows)} steps, thread time, phases wrapped)")
    print("| steps | " + " | ".join(f"{k} ms" for k in PHASES) + " | evaluate calls | samples |")
    print("|" + "---|" * (len(PHASES) + 3))
    for name in ("all", "top_2pct", "top_1pct"):
        s = out[name]
        print(f"| {name} ({s['steps']}) | " + " | ".join(f"{s[f'{k}_ms_mean']:.3f}" for k in PHASES)
              + f" | {s['evaluate_calls_mean']:.2f} | {s['samples_mean']:.1f} |")
    if oracle:
        med = {k: float(np.median([o[k] for o in oracle])) for k in ("samples_now", "n_slope", "n_curv", "d_m")}
        print(f"oracle on the {len(oracle)} slowest steps (medians): samples now {med['samples_now']:.0f}; "
              f"intervals with the true slope {med['n_slope']:.0f}, with the true concavity {med['n_curv']:.0f}; "
              f"segment {med['d_m'] * 100:.1f} cm")
    print(f"loadavg before: {load_before}; after: {out['loadavg_after']}")
    print(f"wrote {dest}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
