"""benchmarks.loop's stall report: the simulator's noted stalls set beside the steal time sampled then."""

from __future__ import annotations

import time

from benchmarks.loop import StealSampler, stalls_beside_steal
from services.simulator.timing import TickTimes


def test_stalls_are_noted_and_matched_with_the_steal_around_them() -> None:
    tt = TickTimes()
    tt.note("late", TickTimes.STALL_NOTED_MS / 2)  # below the threshold: not a stall
    tt.note("overrun", 7.0)
    assert [(k, ms) for _, k, ms in tt.stalls] == [("overrun", 7.0)]
    steal = StealSampler()
    t = time.time()
    steal.samples = [(t - 1.0, 100), (t - 0.05, 100), (t + 0.05, 103), (t + 1.0, 103)]  # 3 jiffies around t
    checks = [[t - 0.51, 8.0], [t - 0.2, 2.0]]  # the first (t-0.51 .. t-0.502) overlaps the stall t-0.505 .. t-0.5
    report = stalls_beside_steal([[t, "late", 12.0], [t - 0.5, "overrun", 5.0], [t + 5, "late", 9.0]], steal,
                                 t - 1.0, t + 1.0, checks)
    assert report["n_stalls"] == 2 and report["n_stalls_with_steal"] == 1  # the one at t + 5 is outside
    assert [r["during_contact_check"] for r in report["stalls"]] == [False, True]
    assert report["n_stalls_during_contact_check"] == 1 and report["contact_checks_ge_1ms"] == 2
    assert report["stalls"][0]["steal_ms"] == 3 * 1e3 / steal.hz and report["stalls"][1]["steal_ms"] == 0.0
    assert report["steal_ms_total"] == 3 * 1e3 / steal.hz
    with StealSampler(period_s=0.005) as live:  # the real /proc/stat, where there is one
        time.sleep(0.05)
    assert StealSampler.read() is None or len(live.samples) >= 3
