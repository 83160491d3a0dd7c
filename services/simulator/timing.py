"""The simulator's timing: the tick's schedule (`TickClock`: deadlines on time.perf_counter,
overruns counted and re-anchored), and the loop's latency as the robot sees it (`CommandLatency`:
state published -> the first command answering it) and where a tick's period goes (`TickTimes`),
both as fixed-bin histograms (`count_ms`), read by benchmarks through sim.control "latency"."""

from __future__ import annotations

import collections
import math
import threading
import time

import numpy as np


class CommandLatency:
    """The loop's latency as the robot sees it: state published (t_wall) -> the first command
    answering that state received. A histogram (10 us bins below 5 ms, 0.1 ms to 50 ms, 5 ms
    to 1 s, then overflow), so a 10-minute run costs no memory; stamps of the last RING states."""

    RING = 1024
    EDGES_MS = np.concatenate([np.arange(0.0, 5.0, 0.01), np.arange(5.0, 50.0, 0.1),
                               np.arange(50.0, 1000.0 + 1e-9, 5.0), [1e9]])

    def __init__(self) -> None:
        self._stamp = np.full(self.RING, -1, dtype=np.int64)
        self._t_wall = np.zeros(self.RING)
        self.counts = np.zeros(len(self.EDGES_MS) - 1, dtype=np.int64)
        # the command's own hop: its t_wall (the controller's time.time() before the put) -> receipt
        self.hop_counts = np.zeros(len(self.EDGES_MS) - 1, dtype=np.int64)
        self.n = 0

    def published(self, stamp: int, t_wall: float) -> None:
        i = stamp % self.RING
        self._stamp[i], self._t_wall[i] = stamp, t_wall

    def answered(self, stamp: int, t_recv: float, t_sent: object = None) -> None:
        """t_sent: the command's t_wall as it came (checked here: a stranger's field)."""
        i = stamp % self.RING
        if self._stamp[i] != stamp:
            return  # older than the ring: not counted (it is an old_command anyway)
        self._stamp[i] = -1  # only the first command answering a state
        self.n += count_ms(self.counts, (t_recv - self._t_wall[i]) * 1e3)
        if isinstance(t_sent, (int, float)) and not isinstance(t_sent, bool) and math.isfinite(t_sent):
            count_ms(self.hop_counts, (t_recv - float(t_sent)) * 1e3)


def count_ms(counts: np.ndarray, ms: float) -> int:
    """Add ms to a histogram on CommandLatency.EDGES_MS; returns 1."""
    k = int(np.searchsorted(CommandLatency.EDGES_MS, max(ms, 0.0), side="right")) - 1
    counts[min(k, len(counts) - 1)] += 1
    return 1



class TickTimes:
    """Where a tick's period goes, for the latency benchmark (histograms as CommandLatency's):
    busy = the simulator's own work per tick (publish the state, persist it, integrate, bound
    the contact), late = how long after its deadline the tick's thread woke (the OS's share).
    `stalls`: the latest wake-ups late by, and overruns of, STALL_NOTED_MS or more, with their
    wall-clock time (t_wall, "late" | "overrun", ms), so that a benchmark can set them beside
    what the machine did then (its steal time)."""

    STALL_NOTED_MS = 4.0
    STALLS_KEPT = 64

    def __init__(self) -> None:
        self.busy = np.zeros(len(CommandLatency.EDGES_MS) - 1, dtype=np.int64)
        self.late = np.zeros(len(CommandLatency.EDGES_MS) - 1, dtype=np.int64)
        self.stalls: collections.deque[tuple[float, str, float]] = collections.deque(maxlen=self.STALLS_KEPT)
        # the contact thread's exact checks (t_wall at the start, ms): which of them ran during a stall
        self.checks: collections.deque[tuple[float, float]] = collections.deque(maxlen=4 * self.STALLS_KEPT)

    def note(self, kind: str, ms: float) -> None:
        if ms >= self.STALL_NOTED_MS:
            self.stalls.append((time.time(), kind, round(ms, 3)))


class TickClock:
    """The tick's schedule: a deadline every dt on time.perf_counter (so the rate does not drift).
    `wait` counts the tick's busy time, sleeps to the deadline, then counts how late the thread woke
    (TickTimes); a tick that overran its period counts the periods missed (`missed`) and
    re-anchors the schedule at now (no burst of catch-up ticks). Guarded by `lock` (the
    simulation's) for the counters."""

    def __init__(self, dt: float, times: TickTimes, lock: threading.Lock) -> None:
        self.dt = dt
        self.times = times
        self.lock = lock
        self.missed = 0  # deadline overruns, in periods
        self.deadline = self.woke = time.perf_counter()

    def start(self) -> None:
        """Anchor the schedule at now (the loop's first tick)."""
        self.deadline = self.woke = time.perf_counter()

    def wait(self, stop: threading.Event) -> bool:
        """Wait for the next deadline; True when `stop` was set meanwhile (the loop ends)."""
        self.deadline += self.dt
        now = time.perf_counter()
        with self.lock:
            count_ms(self.times.busy, (now - self.woke) * 1e3)
        if now > self.deadline:  # the loop overran: count the missed periods, re-anchor (no burst)
            missed = 1 + int((now - self.deadline) / self.dt)
            with self.lock:
                self.missed += missed
                self.times.note("overrun", (now - self.deadline) * 1e3)
            self.deadline = now
        elif stop.wait(self.deadline - now):
            return True
        self.woke = time.perf_counter()
        with self.lock:
            count_ms(self.times.late, (self.woke - self.deadline) * 1e3)
            self.times.note("late", (self.woke - self.deadline) * 1e3)
        return False
