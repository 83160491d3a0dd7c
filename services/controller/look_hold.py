"""The controller's hold at a viewpoint (a look_then_pass route, services/planner/looks.py).

A plan.path body may carry `look` {viewpoint [3], yaw, n_looks, hold_s}: the route ends at the
viewpoint, and there the robot holds, braking (the model's brake input as the nominal: the filter
still has the last word), until the planner sends the next route (the passage opened, or the long
way). The camera is aimed at `yaw` (ctrl.cmd `look_yaw`: the simulator renders its views there,
the map store fuses them) from APPROACH_M before the viewpoint on (shared.planning.lookpass: the
views on the approach count; the planner re-checks the passage at every map version and sends
the route through as soon as it opens, so often there is no stop at all).
The hold has its own timeout: `hold_s` + HOLD_SLACK_S after the
robot arrived it asks the planner again (which then falls back), and the stall replans of the goal
book are held back meanwhile (holding is not stalling). A plan without `look` ends any hold.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from shared.planning.lookpass import APPROACH_M  # the camera at the passage from this near the viewpoint [m]

HOLD_SLACK_S = 2.0  # past the planner's hold_s: its answer had this long to come
HOLD_AT_M = 0.25  # at the viewpoint within this [m] (the planner's looks.ARRIVED_M)
MAX_HOLD_S = 60.0


@dataclass(frozen=True)
class LookOrder:
    goal_id: str
    plan_version: int
    viewpoint: np.ndarray  # [3]
    yaw: float
    n_looks: int
    hold_s: float


def parse_look(body: dict) -> tuple[str, dict[str, object] | None]:
    """(plan_kind, look fields or None) of a plan.path body; ValueError naming the field when malformed."""
    kind = body.get("plan_kind", "direct")
    if kind not in ("direct", "look_then_pass", "fallback"):
        raise ValueError(f"plan_kind: expected direct, look_then_pass or fallback, got {str(kind)[:40]!r}")
    look = body.get("look")
    if look is None:
        return str(kind), None
    if not isinstance(look, dict):
        raise ValueError(f"look: expected a map, got {type(look).__name__}")
    try:
        vp = np.asarray(look.get("viewpoint"), dtype=np.float64)
    except (TypeError, ValueError):
        vp = np.empty(0)
    if vp.shape != (3,) or not np.isfinite(vp).all() or np.abs(vp).max() > 1e5:
        raise ValueError("look.viewpoint: expected 3 finite coordinates (|x| <= 1e5 m)")
    yaw, n, hold = look.get("yaw"), look.get("n_looks"), look.get("hold_s")
    if isinstance(yaw, bool) or not isinstance(yaw, (int, float)) or not math.isfinite(yaw):
        raise ValueError(f"look.yaw: expected a finite number, got {yaw!r}")
    if isinstance(n, bool) or not isinstance(n, int) or not 0 <= n <= 1000:
        raise ValueError(f"look.n_looks: expected an integer in [0, 1000], got {n!r}")
    if isinstance(hold, bool) or not isinstance(hold, (int, float)) or not (0 < hold <= MAX_HOLD_S):
        raise ValueError(f"look.hold_s: expected a number in (0, {MAX_HOLD_S:g}] s, got {hold!r}")
    if kind != "look_then_pass":
        raise ValueError(f"look: only a look_then_pass plan holds at a viewpoint, this one is {kind}")
    return str(kind), {"viewpoint": vp, "yaw": float(yaw), "n_looks": int(n), "hold_s": float(hold)}


class LookHold:
    """The look order of the route followed, and whether the robot holds now (module docstring)."""

    def __init__(self) -> None:
        self.order: LookOrder | None = None
        self.plan_kind = "direct"  # of the route followed (telemetry)
        self.t_arrived: float | None = None
        self.holding = False  # this tick's
        self.aiming = False  # this tick's: the camera at the passage (on the approach or holding)
        self.expired = 0  # holds that timed out (the planner asked again)

    def followed(self, goal_id: str, plan_version: int, kind: str, look: dict[str, object] | None) -> None:
        """A route was taken for goal_id (GoalBook.planned said yes): its look replaces any other."""
        self.plan_kind = kind
        self.t_arrived = None
        self.order = None if look is None else LookOrder(goal_id, plan_version, **look)  # type: ignore[arg-type]

    def step(self, goal_id: str | None, active: bool, position: np.ndarray,  # position [3]
             now: float | None = None) -> tuple[bool, bool]:
        """(hold this tick, ask the planner again now): the ask comes once, when the hold times out."""
        o = self.order
        self.holding = self.aiming = False
        if o is None or not active or goal_id != o.goal_id:
            return False, False
        now = time.monotonic() if now is None else now
        if self.t_arrived is None:
            away = float(np.linalg.norm(position - o.viewpoint))
            self.aiming = away <= APPROACH_M
            if away > HOLD_AT_M:
                return False, False
            self.t_arrived = now
        if now - self.t_arrived > o.hold_s + HOLD_SLACK_S:
            self.order = None  # given up: the route's end is here (the robot stays), and a route is asked for
            self.expired += 1
            return False, True
        self.holding = self.aiming = True
        return True, False

    @property
    def look_yaw(self) -> float | None:
        """The camera's yaw this tick [rad] while it is aimed at the passage, else None (the heading)."""
        return self.order.yaw if self.aiming and self.order is not None else None
