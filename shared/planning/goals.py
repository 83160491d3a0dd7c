"""The controller's goal bookkeeping, without any transport: one goal at a time, its status,
the plan it follows, when it is reached, stalled or needs a new route.

    book = GoalBook(model, on_change=publish)       # on_change(goal) after every status change
    book.set("g1", [x, y, z], None, 0.2)           # -> "planning"
    book.planned("g1", plan)                       # -> "active", following the plan
    u_ref, replan = book.reference(x, params)       # every tick: tracker input, or brake

Statuses: planning -> active -> reached | aborted (collision, stalled) | canceled, and
planning | active -> unreachable (the planner found no route; the robot holds, it is never
sent towards a dead end). A goal without a planner (`fly_direct`) uses the nominal
controller straight to the goal, with the filter as the only guard.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal, cast

import numpy as np

from shared.params import Params
from shared.planning.path import Plan
from shared.planning.tracker import PathTracker
from shared.safety.dynamics import nominal_input
from shared.safety.interfaces import RelativeDegree2, RobotModel

GoalStatus = Literal["planning", "active", "reached", "aborted", "canceled", "unreachable"]
GOAL_STATUSES: tuple[GoalStatus, ...] = ("planning", "active", "reached", "aborted", "canceled", "unreachable")
FINAL: frozenset[str] = frozenset({"reached", "aborted", "canceled", "unreachable"})


@dataclass
class Goal:
    id: str
    position: np.ndarray  # [3]
    heading: float | None
    tolerance: float
    status: GoalStatus = "planning"
    reason: str = ""
    plan_version: int = 0
    tracker: PathTracker | None = None
    direct: bool = False  # no planner: nominal controller straight to the goal
    best_remaining: float = math.inf
    t_best: float = field(default_factory=time.monotonic)
    t_last_replan: float = -math.inf

    @property
    def plan(self) -> Plan | None:
        return self.tracker.plan if self.tracker is not None else None


class GoalBook:
    """One goal at a time; `on_change(goal)` is called after every status change."""

    def __init__(self, model: RobotModel, on_change: Callable[[Goal], None] | None = None, *, stall_s: float = 30.0,
                 reached_speed: float = 0.1, stray_m: float = 0.6, replan_stall_s: float = 4.0,
                 replan_every_s: float = 1.0) -> None:
        self.model = model
        self.on_change = on_change or (lambda g: None)
        self.stall_s = stall_s  # abort when the route has not shortened by 5 cm for this long
        self.reached_speed = reached_speed
        self.stray_m = stray_m  # ask for a new route when this far from the plan
        self.replan_stall_s = replan_stall_s  # ... or when no progress for this long
        self.replan_every_s = replan_every_s  # at most one request per this period
        self.goal: Goal | None = None

    # -- changes --------------------------------------------------------------------------
    def _status(self, g: Goal, status: GoalStatus, reason: str) -> None:
        g.status, g.reason = status, reason
        self.on_change(g)

    def set(self, gid: str, position: Any, heading: float | None, tolerance: float) -> Goal:  # position [3]
        """A new goal (status planning); an active one is canceled first. Raises ValueError
        naming the field for a bad position, heading or tolerance, and changes nothing then."""
        try:
            pos = np.asarray(position, dtype=np.float64)
        except (TypeError, ValueError):
            pos = np.empty(0)
        if pos.shape != (3,) or not np.isfinite(pos).all():
            raise ValueError(f"position: expected 3 finite numbers, got {position!r}")
        if (isinstance(tolerance, bool) or not isinstance(tolerance, (int, float))
                or not (math.isfinite(tolerance) and tolerance > 0)):
            raise ValueError(f"tolerance: expected a positive number, got {tolerance!r}")
        if heading is not None and (isinstance(heading, bool) or not isinstance(heading, (int, float))
                                    or not math.isfinite(heading)):
            raise ValueError(f"heading: expected a finite number, got {heading!r}")
        old = self.goal
        if old is not None and old.status not in FINAL:
            self._status(old, "canceled", "replaced by a new goal")
        height = self.model.height  # a planar model's; None for one that moves in 3D
        if self.model.planar and height is not None:
            pos = pos.copy()
            pos[2] = float(height)
        self.goal = Goal(gid, pos, None if heading is None else float(heading), float(tolerance))
        self.on_change(self.goal)
        return self.goal

    def _current(self, gid: str) -> Goal:
        g = self.goal
        if g is None or g.id != gid:
            raise ValueError(f"id: no goal {gid!r}")
        return g

    def cancel(self, gid: str) -> Goal:
        g = self._current(gid)
        if g.status not in FINAL:
            self._status(g, "canceled", "canceled by request")
        return g

    def planned(self, gid: str, plan: Plan, version: int, params: Params) -> bool:
        """Follow `plan` (version `version`) for goal `gid`; False if it is not the current
        goal, the goal is over, or the version is not newer than the one followed."""
        g = self.goal
        if g is None or g.id != gid or g.status in FINAL or version <= g.plan_version:
            return False
        if not plan.ok:
            g.tracker = None
            self._status(g, "unreachable", f"{plan.reason}: {plan.detail}")
            return True
        g.tracker = PathTracker(plan, params)
        g.plan_version = version
        g.direct = False
        g.best_remaining, g.t_best = math.inf, time.monotonic()
        if g.status == "planning":
            self._status(g, "active", "following the plan")
        return True

    def refuse(self, gid: str, reason: str) -> None:
        """No route can be had for goal gid (the planner failed): unreachable, the robot holds."""
        g = self.goal
        if g is not None and g.id == gid and g.status not in FINAL:
            g.tracker = None
            self._status(g, "unreachable", reason)

    def fly_direct(self, gid: str, reason: str) -> None:
        g = self._current(gid)
        if g.status == "planning":
            g.direct = True
            self._status(g, "active", reason)

    def abort(self, reason: str) -> None:
        g = self.goal
        if g is not None and g.status not in FINAL:
            self._status(g, "aborted", reason)

    # -- every tick -----------------------------------------------------------------------
    def reference(self, x: np.ndarray, params: Params, now: float | None = None,
                  rejoin: bool = False) -> tuple[np.ndarray, bool]:
        """(u_ref, replan wanted). Without an active goal, or while planning: the brake input. `rejoin`:
        the tracker heads back to the route first (PathTracker.step; while a stall released the rows)."""
        now = time.monotonic() if now is None else now
        g = self.goal
        if g is None or g.status != "active":
            return self.model.brake(x, params), False
        p = self.model.position(x)
        dist = math.hypot(*(p - g.position).tolist())  # (3-vectors: math, not numpy's per-call overhead)
        speed = (math.hypot(*cast(RelativeDegree2, self.model).position_velocity(x).tolist())
                 if self.model.position_relative_degree == 2 else 0.0)
        if dist <= g.tolerance and speed < self.reached_speed:
            self._status(g, "reached", f"within {g.tolerance} m")
            return self.model.brake(x, params), False
        if g.direct or g.tracker is None:
            remaining, u_ref, strayed = dist, nominal_input(self.model, x, g.position, params), False
        else:
            tp = g.tracker.step(self.model, x, rejoin=rejoin)
            remaining = tp.remaining + dist * (tp.remaining < 1e-9)
            u_ref, strayed = tp.u_ref, tp.cross_track > self.stray_m
        if remaining < g.best_remaining - 0.05:
            g.best_remaining, g.t_best = remaining, now
        elif now - g.t_best > self.stall_s:
            self._status(g, "aborted", f"stalled: no progress for {self.stall_s:.0f} s at {dist:.2f} m")
            return self.model.brake(x, params), False
        replan = (not g.direct and (strayed or now - g.t_best > self.replan_stall_s)
                  and now - g.t_last_replan >= self.replan_every_s)
        if replan:
            g.t_last_replan = now
        return u_ref, replan


# -- the checks a new goal passes before it reaches the controller (HTTP and ROS alike) ---------

def bounds_of_summary(reply: dict[str, Any] | None) -> tuple[list[float], list[float]] | None:
    """The splat-centre bounds (lo, hi) of a map store's map.query summary reply; None for no
    reply, an error, an empty map or malformed bounds (no bounds to hold a goal to)."""
    if not reply or not reply.get("ok", True) or not reply.get("n_splats", 1):
        return None
    try:
        lo = [float(v) for v in reply["bounds_min"]]
        hi = [float(v) for v in reply["bounds_max"]]
    except (KeyError, TypeError, ValueError):
        return None
    if len(lo) != 3 or len(hi) != 3 or not all(math.isfinite(v) for v in lo + hi):
        return None
    return lo, hi


def outside_bounds(position: Any, bounds: tuple[list[float], list[float]] | None,
                   margin_m: float) -> tuple[str, list[float], list[float]] | None:
    """(reason, lo, hi) when `position` [3] lies outside `bounds` widened by `margin_m` (the
    planner's pad); None when inside or when there are no bounds. The goal's other checks (in an
    obstacle, no route) are the planner's, through the controller's answer."""
    if bounds is None:
        return None
    lo = [v - margin_m for v in bounds[0]]
    hi = [v + margin_m for v in bounds[1]]
    p = [float(v) for v in position]
    if all(a <= q <= b for a, q, b in zip(lo, p, hi, strict=True)):
        return None
    box = " x ".join(f"[{a:.2f}, {b:.2f}]" for a, b in zip(lo, hi, strict=True))
    return (f"outside_map: the goal {[round(q, 3) for q in p]} is outside the map's bounds {box} m "
            f"(the splat centres -+ {margin_m:g} m)", lo, hi)
