"""One side of an old-vs-new barrier comparison, run in its own interpreter (benchmarks.barrier
--indoor starts it once in a git worktree of the baseline and once here, alternately).

    python benchmarks/barrier_ab.py CASE.npz   # prints one JSON object

It uses only what both sides have: SplatMap, SafetyBarrier(map, eps, beta, r_v, tol),
warm_up, evaluate, SafetyFilter.step. From CASE.npz (means, quats, log_scales,
opacity_logits, points [K, 3], starts/goals [L, 3], steps, eps, beta, r_v, tol) it times
`evaluate` at every point in order (warm starts, as along a trajectory; CPU time of this
thread, time.thread_time) and the filter step along closed loops from each start to its goal.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np

import shared
from shared.maps.splatmap import SplatMap
from shared.params import Params
from shared.safety.barrier import SafetyBarrier
from shared.safety.dynamics import DoubleIntegrator3D
from shared.safety.filter import SafetyFilter
from shared.safety.nominal import pd_double_integrator


def main(path: str) -> int:
    z = np.load(path)
    m = SplatMap(means=z["means"], quats=z["quats"], log_scales=z["log_scales"],
                 opacity_logits=z["opacity_logits"], sh_dc=np.zeros((len(z["means"]), 3), np.float32))
    eps, beta, r_v, tol = (float(z[k]) for k in ("eps", "beta", "r_v", "tol"))
    t0 = time.perf_counter()
    bar = SafetyBarrier(m, eps, beta, r_v, tol)
    build_s = time.perf_counter() - t0
    bar.warm_up()
    pts = z["points"]
    eval_ms, n_eval, h = [], [], []
    for p in pts:
        t = time.thread_time()
        v = bar.evaluate(p)
        eval_ms.append((time.thread_time() - t) * 1e3)
        n_eval.append(v.n_evaluated)
        h.append(v.h)
    prm = Params()
    model = DoubleIntegrator3D()
    step_ms, samples = [], []
    for a, b in zip(z["starts"], z["goals"], strict=True):
        filt = SafetyFilter(model, bar, prm)
        x = model.state_from(a)
        for _ in range(int(z["steps"])):
            t = time.thread_time()
            res = filt.step(x, pd_double_integrator(x, b, prm))
            step_ms.append((time.thread_time() - t) * 1e3)
            samples.append(int(res.info.get("backup_samples", 0)))  # the backup row's h evaluations
            x = model.step(x, res.u, 1.0 / prm.control_hz)
    print(json.dumps({"shared": str(shared.__file__), "eval_ms": eval_ms, "n_evaluated": n_eval, "h": h,
                      "step_ms": step_ms, "backup_samples": samples,
                      "index_build_s": build_s}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
