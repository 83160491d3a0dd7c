"""The filter step time on recorded states (a subprocess of benchmarks.adversarial's timing).

    python -m benchmarks.filter_timing STATES.npz   -> one JSON line: median_ms, p90_ms, n

It imports only what every tree it is timed in has (benchmarks.case1, the scenes), so the same
file runs against a baseline tree through PYTHONPATH.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np

from benchmarks import case1
from shared.maps.scenes import make_scene


def time_states(path: str, repeats: int = 3) -> dict[str, float]:
    """Median SafetyFilter.step [ms] over the recorded states in `path` (npz: scene, xs, us), with
    the code this process imports (a baseline tree runs it through PYTHONPATH)."""
    rec = np.load(path)
    sm = make_scene(str(rec["scene"]), seed=0).map
    filt, _ = case1.make_method("planned_0.75", sm, case1.avar_params())
    for x, u in zip(rec["xs"][:50], rec["us"][:50]):  # warm the kernels
        filt.step(x, u)
    ms = []
    for _ in range(repeats):
        filt.reset()
        for x, u in zip(rec["xs"], rec["us"]):
            t0 = time.perf_counter()
            filt.step(x, u)
            ms.append((time.perf_counter() - t0) * 1e3)
    return {"median_ms": float(np.median(ms)), "p90_ms": float(np.percentile(ms, 90)), "n": len(ms)}


if __name__ == "__main__":
    print(json.dumps(time_states(sys.argv[1])))
