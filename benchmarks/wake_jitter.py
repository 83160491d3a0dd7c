"""The machine's own wake-up floor for a real-time loop (a script, not a test; cyclictest in
spirit): one thread at SCHED_FIFO (where allowed) sleeps to absolute deadlines at `--rate-hz`
for `--duration-s` and records how late each wake-up is, with nothing else of splatpilot
running. The simulator's `sim_wake_late_ms` (benchmarks/loop.py) cannot beat this.

    python -m benchmarks.wake_jitter [--rate-hz 200] [--duration-s 120] [--priority 60]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from benchmarks.provenance import RUN_COMMIT, machine
from benchmarks.results import archive_previous, latest

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.wake_jitter", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rate-hz", type=float, default=200.0)
    ap.add_argument("--duration-s", type=float, default=120.0)
    ap.add_argument("--priority", type=int, default=60, help="SCHED_FIFO priority (0: normal scheduling)")
    ap.add_argument("--out", default=str(latest("wake_jitter")))
    a = ap.parse_args(argv)
    policy = "other"
    if a.priority:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(a.priority))
            policy = f"fifo {a.priority}"
        except PermissionError as e:
            print(f"wake_jitter: SCHED_FIFO refused ({e}); normal scheduling")
    load0 = os.getloadavg()
    dt = 1.0 / a.rate_hz
    n = int(a.duration_s * a.rate_hz)
    late = np.empty(n)
    deadline = time.perf_counter() + dt
    for k in range(n):
        left = deadline - time.perf_counter()
        if left > 0:
            time.sleep(left)
        late[k] = time.perf_counter() - deadline
        deadline += dt
    load1 = os.getloadavg()
    ms = late * 1e3
    row = {"rate_hz": a.rate_hz, "duration_s": a.duration_s, "policy": policy, "wakeups": n,
           "late_ms_p50": round(float(np.percentile(ms, 50)), 3), "late_ms_p99": round(float(np.percentile(ms, 99)), 3),
           "late_ms_p9999": round(float(np.percentile(ms, 99.99)), 3), "late_ms_max": round(float(ms.max()), 3),
           "over_one_period": int(np.sum(late > dt)), "loadavg_1min": [round(load0[0], 2), round(load1[0], 2)]}
    print(json.dumps(row))
    archive_previous(Path(a.out))
    Path(a.out).write_text(json.dumps({"machine": machine(), "commit": RUN_COMMIT, "rows": [row]}, indent=2) + "\n")
    print(f"wake_jitter: wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
