"""The filter's second solve: its numba kernel against its Python reference, on the filter's own instances.

    python -m benchmarks.qp_second_solve [--scene indoor_500k] [--reps 200]

The closed loops of benchmarks.barrier --indoor (the double integrator, PD to each leg's end, 12 legs x 150
ticks) are run once; every second solve filter_input asks for (the safety row's answer broke a further hard
row of the backup set: ConflictAwareQP.solve with `hard` and `guess`) is kept with the QP's last mode at that
moment. Each is then timed `--reps` times in this one process, the two sides interleaved call by call
(this VM's speed swings by 2x within minutes: separate runs cannot compare ~30 us):
- `kernel`: shared.safety.qp_hard_kernels.hard_answer, as ConflictAwareQP._hard_rows_floats calls it
  (the arrays it builds for the numba call included);
- `python`: shared.safety.qp_hard.hard_rows_reference, the path _hard_rows_floats took before stop 48 (its
  lists and the finiteness sum included).
Both answer the same (checked on every instance, bitwise). The QPResult built around either is the same code
and is not timed. Reports the medians of the per-instance medians and their ratio (time.perf_counter);
writes docs/experiments/qp_second_solve/latest.json.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from typing import Any

import numpy as np

from benchmarks.barrier_room import walk
from benchmarks.provenance import RUN_COMMIT, loadavg, machine
from benchmarks.results import archive_previous, latest
from shared.maps.scenes import make_scene
from shared.params import Params
from shared.safety.barrier import SafetyBarrier
from shared.safety.dynamics import DoubleIntegrator3D
from shared.safety.filter import SafetyFilter
from shared.safety.nominal import pd_double_integrator
from shared.safety.qp import ConflictAwareQP
from shared.safety.qp_hard import hard_rows_reference
from shared.safety.qp_hard_kernels import hard_answer

Instance = tuple[np.ndarray, np.ndarray, list[float], np.ndarray, np.ndarray, np.ndarray, Any]


def capture(scene: str, legs: int, steps: int) -> list[Instance]:
    """(u_ref, G, h, lo, hi, guess, last mode) of every second solve in the closed loops."""
    prm = Params()
    m = make_scene(scene).map
    pts = walk(m, legs, steps, seed=7)
    bar = SafetyBarrier(m, prm.eps, prm.beta, prm.r_v, prm.barrier_tol)
    bar.warm_up()
    model = DoubleIntegrator3D()
    got: list[Instance] = []
    solve = ConflictAwareQP.solve

    def spy(qp: ConflictAwareQP, u_ref: np.ndarray, safety: Any, u_min: np.ndarray, u_max: np.ndarray,
            *args: Any, **kw: Any) -> Any:
        hard, guess = kw.get("hard", ()), kw.get("guess")
        perception = [*args[:2], kw.get("perception_pi"), kw.get("perception_eta")]  # filter_input passes them
        if hard and guess is not None and all(r is None for r in perception):
            rows = ([safety] if math.isfinite(safety.b) else []) + [r for r in hard if math.isfinite(r.b)]
            key = (qp.m, len(rows), ())
            last = qp._last_mode if qp._mode_key == key else None
            got.append((np.array(u_ref, dtype=np.float64), np.array([r.A for r in rows], dtype=np.float64),
                        [float(r.b) for r in rows], np.array(u_min, dtype=np.float64),
                        np.array(u_max, dtype=np.float64), np.array(guess, dtype=np.float64), last))
        return solve(qp, u_ref, safety, u_min, u_max, *args, **kw)

    ConflictAwareQP.solve = spy  # type: ignore[method-assign]
    try:
        for leg in range(legs):
            filt = SafetyFilter(model, bar, prm)
            x, goal = model.state_from(pts[leg * steps]), pts[leg * steps + steps - 1]
            for _ in range(steps):
                res = filt.step(x, pd_double_integrator(x, goal, prm))
                x = model.step(x, res.u, 1.0 / prm.control_hz)
    finally:
        ConflictAwareQP.solve = solve  # type: ignore[method-assign]
    return got


def run_kernel(inst: Instance) -> Any:
    r, G, h, lo, hi, guess, last = inst
    return hard_answer(r, G, h, lo, hi, guess, last)


def run_python(inst: Instance) -> Any:
    r, G, h, lo, hi, guess, last = inst
    return hard_rows_reference(r.tolist(), G.tolist(), h, lo.tolist(), hi.tolist(), guess.tolist(), last)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", default="indoor_500k")
    ap.add_argument("--legs", type=int, default=12)
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--reps", type=int, default=200)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    load_before = loadavg()
    insts = capture(a.scene, a.legs, a.steps)
    if not insts:
        raise SystemExit(f"{a.scene}: no second solve in {a.legs} x {a.steps} ticks")
    med = {"kernel": [], "python": []}
    same = 0
    for inst in insts:
        ref, new = run_python(inst), run_kernel(inst)
        same += ref == new
        t = {"kernel": [], "python": []}
        for _ in range(a.reps):  # interleaved call by call
            for side, fn in (("kernel", run_kernel), ("python", run_python)):
                t0 = time.perf_counter()
                fn(inst)
                t[side].append(time.perf_counter() - t0)
        for side in med:
            med[side].append(float(np.median(t[side])) * 1e6)
    out = {"machine": machine(), "commit": RUN_COMMIT, "scene": a.scene, "legs": a.legs, "steps": a.steps,
           "reps": a.reps, "clock": "time.perf_counter", "loadavg_before": load_before, "loadavg_after": loadavg(),
           "second_solves": len(insts), "same_answer": same,
           "kernel_us_median": float(np.median(med["kernel"])), "python_us_median": float(np.median(med["python"])),
           "kernel_us_p99": float(np.percentile(med["kernel"], 99)),
           "python_us_p99": float(np.percentile(med["python"], 99))}
    out["kernel_over_python"] = out["kernel_us_median"] / out["python_us_median"]
    dest = latest("qp_second_solve") if a.out is None else a.out
    archive_previous(dest)
    with open(dest, "w") as f:
        json.dump(out, f, indent=2)
    print(f"{a.scene}: {len(insts)} second solves in {a.legs} x {a.steps} ticks, the same answer on {same}; "
          f"per solve, median of the instances' medians: kernel {out['kernel_us_median']:.1f} us, python "
          f"{out['python_us_median']:.1f} us ({out['kernel_over_python']:.2f}x); p99 {out['kernel_us_p99']:.1f} / "
          f"{out['python_us_p99']:.1f} us")
    print(f"loadavg before: {load_before}; after: {out['loadavg_after']}; wrote {dest}")
    return 0 if same == len(insts) else 1


if __name__ == "__main__":
    raise SystemExit(main())
