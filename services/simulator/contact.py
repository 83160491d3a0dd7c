"""The simulator's contact checker: the clearance of the robot ball (radius r_v) to the 1-sigma
splat ellipsoids of the ground truth (shared.safety.contact.GroundTruthContact), exact, or a
certified lower bound while the robot has moved less than half the last exact clearance; and the
contact thread that takes the exact checks off the tick (start_contact_checker): every position
the bound cannot clear is checked, in order, and a contact is reported with the stamp of the tick
where it happened, a few ms late (<= CONTACT_LAG_MAX ticks).

`ContactChecks` is a part of `services.simulator.simulation.Simulation` (its base class): it works
on the simulation's state, under the simulation's lock.
"""

from __future__ import annotations

import collections
import logging
import os
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from services.simulator.timing import TickTimes
from shared.safety.contact import GroundTruthContact

log = logging.getLogger("splatpilot.simulator")

# Positions the contact checker may have unchecked before a tick waits for it: at 500 Hz,
# 0.2 s of motion (the checker reports a contact at most that late; it never skips one)
CONTACT_LAG_MAX = 100


def _below_the_tick() -> None:
    """Run the calling thread one SCHED_FIFO priority below the one it inherited from the tick's
    thread (a no-op at normal scheduling). At the tick's own priority an exact contact check held
    a CPU the waking tick needed; at normal priority it was preempted while holding the GIL the
    tick needed, which was worse (docs/decisions/0009-contact-check-below-the-tick.md). One below:
    the tick preempts it, nothing else of the loop does."""
    try:
        if os.sched_getscheduler(0) == os.SCHED_FIFO:
            prio = os.sched_getparam(0).sched_priority
            if prio > 1:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio - 1))
    except (OSError, AttributeError) as e:  # AttributeError: no sched_* on this platform
        log.warning("simulator: contact thread priority unchanged: %s", e)



class ContactChecks:
    """The contact half of Simulation (see the module docstring). The attributes are the
    simulation's, set up by Simulation.__init__."""

    contact: GroundTruthContact | None
    model: Any
    x: np.ndarray
    seq: int
    t: float
    collided: bool
    collisions: int
    in_contact: bool
    clearance: float | None
    tick_times: TickTimes
    contact_lag_max: int  # the most positions ever waiting for the checker
    contact_waits: int  # ticks that waited for the checker (it was CONTACT_LAG_MAX behind)
    _lock: threading.Lock
    _exact: tuple[np.ndarray, float, int] | None  # last exact clearance check
    # the ticks' positions the certified bound could not clear, oldest first, as (seq, t, position)
    _pending: collections.deque[tuple[int, float, np.ndarray]] | None
    _pending_cv: threading.Condition
    _on_contact: Callable[[dict], None]
    _checker_stop: threading.Event

    def _update_clearance(self, exact: bool = True) -> tuple[float, int] | None:
        """Clearance of the robot ball; exact, or a certified lower bound between exact checks.

        The clearance is 1-Lipschitz in the position, so after moving d from the last exact
        check (clearance c0) it is >= c0 - d. While d < c0 / 2 that bound is positive and
        no contact is possible: the exact check (ms at 500K splats) is skipped.
        """
        if self.contact is None:
            return None
        p = np.asarray(self.model.position(self.x), dtype=np.float64)
        if not exact and self._exact is not None:
            p0, c0, i0 = self._exact
            moved = float(np.linalg.norm(p - p0))
            if c0 > 0.0 and moved < 0.5 * c0:
                self.clearance = c0 - moved
                return self.clearance, i0
        c, i = self.contact.clearance(p)
        self._exact = (p, c, i)
        self.clearance = c
        return c, i

    def _certified(self, p: np.ndarray) -> bool:
        """Whether the last exact check proves p clear (1-Lipschitz bound, see _update_clearance);
        sets the clearance to that bound when it does."""
        if self._exact is None:
            return False
        p0, c0, _ = self._exact
        moved = float(np.linalg.norm(p - p0))
        if c0 > 0.0 and moved < 0.5 * c0:
            self.clearance = c0 - moved
            return True
        return False

    def _contact_at(self, clearance: float, splat: int, seq: int, t: float, p: np.ndarray) -> dict | None:
        """Contact bookkeeping for the position of tick seq (ticks in order): the sim.collision
        body if the robot just came into contact there, else None."""
        touching = clearance < 0.0
        entered = touching and not self.in_contact
        self.in_contact = touching
        if not entered:
            return None
        self.collided = True
        self.collisions += 1
        return {"stamp": seq, "t": t, "position": p.tolist(), "clearance": clearance, "splat": splat}

    def start_contact_checker(self, on_contact: Callable[[dict], None], stop: threading.Event) -> threading.Thread:
        """Move the exact contact checks off the tick: ms at 500K splats (p99 tens of ms on a busy
        machine), longer than a period at 200-500 Hz. The tick still clears every position it can
        with the certified bound; the others are checked, in tick order and every one of them, by
        this thread, which reports a contact (on_contact(sim.collision body), stamped with the tick
        where it happened) a few ms late. Ground truth is never skipped: a tick waits while
        CONTACT_LAG_MAX positions are still unchecked. The thread inherits the process's
        priority (the robot's truth, not background work)."""
        with self._lock:
            self._pending, self._on_contact, self._checker_stop = collections.deque(), on_contact, stop
        thread = threading.Thread(target=self._check_contacts, args=(stop,), name="contact", daemon=True)
        thread.start()
        return thread

    def drain_contact_checks(self, timeout_s: float) -> bool:
        """Wait until the checker has checked every pending position (True), at most timeout_s."""
        end = time.monotonic() + timeout_s
        with self._pending_cv:
            while self._pending and (left := end - time.monotonic()) > 0:
                self._pending_cv.wait(left)
            return not self._pending

    def _check_contacts(self, stop: threading.Event) -> None:
        _below_the_tick()
        assert self.contact is not None and self._pending is not None
        while True:
            with self._pending_cv:
                while not self._pending and not stop.is_set():
                    self._pending_cv.wait(0.1)
                if stop.is_set():
                    return
                seq, t, p = self._pending[0]
                done = self._certified(p)  # an exact check meanwhile may clear it
            if not done:
                t_wall, t0 = time.time(), time.perf_counter()
                c, i = self.contact.clearance(p)  # the slow part, outside the lock
                check_ms = (time.perf_counter() - t0) * 1e3
            with self._pending_cv:
                if not done and check_ms >= 1.0:
                    self.tick_times.checks.append((t_wall, round(check_ms, 3)))
                self._pending.popleft()
                if not done:
                    self._exact, self.clearance = (p, c, i), c
                    hit = self._contact_at(c, i, seq, t, p)
                else:  # cleared by the bound: no contact there
                    hit, self.in_contact = None, False
                self._pending_cv.notify_all()
            if hit is not None:
                self._on_contact(hit)

    def _contact_after_step(self) -> dict | None:
        """Under the lock, right after a step: the contact check of the new position. With the
        checker started, the position is cleared by the certified bound or queued for the
        checker (a tick waits while CONTACT_LAG_MAX are queued: never skipped) and None is
        returned (the checker reports a contact); without it, the inline check's sim.collision
        body if the robot just came into contact, else None."""
        if self._pending is not None and self.contact is not None:
            p = np.asarray(self.model.position(self.x), dtype=np.float64)
            if not self._pending and self._certified(p):
                self.in_contact = False
                return None
            while len(self._pending) >= CONTACT_LAG_MAX and not self._checker_stop.is_set():  # never skip it
                self.contact_waits += 1
                self._pending_cv.wait(0.05)
            self._pending.append((self.seq, self.t, p))
            self.contact_lag_max = max(self.contact_lag_max, len(self._pending))
            self._pending_cv.notify_all()
            return None
        hit = self._update_clearance(exact=False)
        if hit is None:
            return None
        clearance, splat = hit
        return self._contact_at(clearance, splat, self.seq, self.t,
                                np.asarray(self.model.position(self.x), dtype=np.float64))
