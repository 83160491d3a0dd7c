"""How long the safety service's per-state path waits while a safety/risk query of the largest
allowed size (4096 points) runs beside it: two threads, two barriers over one index, as in
services/safety (python -m benchmarks.risk_stall)."""

import threading
import time

import numpy as np

from shared.maps.scenes import make_scene
from shared.safety.barrier import SafetyBarrier
from shared.safety.spatial_index import SpatialIndex

sc = make_scene("adirondacks")
ix = SpatialIndex(sc.map)
hot = SafetyBarrier.from_index(ix, 0.75, 50, 0.15)
risk = SafetyBarrier.from_index(ix, 0.75, 50, 0.15)
pts = np.random.default_rng(0).uniform([-10, -10, 0.3], [10, 10, 2.5], (4096, 3))
risk.risk_min(pts[:10])
hot.evaluate(np.array([0, 0, 1.0]))
t = time.perf_counter()
risk.risk_min(pts)
print(f"4096-point query alone: {(time.perf_counter() - t) * 1e3:.0f} ms")
gaps: list[float] = []
stop = threading.Event()


def hot_loop() -> None:
    last = time.perf_counter()
    while not stop.is_set():
        hot.evaluate(np.array([1.0, 2.0, 1.0]))
        now = time.perf_counter()
        gaps.append(now - last)
        last = now
        time.sleep(0.001)


th = threading.Thread(target=hot_loop)
th.start()
time.sleep(0.2)
for _ in range(5):
    risk.risk_min(pts)
stop.set()
th.join()
print(f"per-state path: longest gap between evaluations during 5 queries: {max(gaps) * 1e3:.1f} ms "
      f"(p99 {np.percentile(gaps, 99) * 1e3:.1f} ms; 1 ms sleep per loop)")
