"""A nominal controller that follows a plan: a carrot on the path, at the plan's speed.

Double integrator: the carrot is the plan sample `lookahead(v)` metres of arc length past
the nearest sample; the desired velocity points at it with the plan's speed there (the
profile already slows for curves and stops at the goal), and the input is the velocity
error times kd, clipped to the box. Planar models steer to the carrot with their own goto
law, at most at the plan's speed. The tracker knows nothing of obstacles: its output is
u_ref for the unchanged safety filter.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import cast

import numpy as np

from shared.params import Params
from shared.planning.path import Plan
from shared.safety.interfaces import RelativeDegree2, RobotModel
from shared.safety.nominal import accel_input, unicycle_goto


@dataclass
class TrackPoint:
    u_ref: np.ndarray  # [m] nominal input
    index: int  # nearest plan sample
    cross_track: float  # distance from the robot to that sample [m]
    remaining: float  # arc length left to the goal [m]
    carrot: np.ndarray  # [3]


class PathTracker:
    """Follows one plan; `index` only moves forwards (within a search window)."""

    WINDOW_M = 2.0  # how far ahead of the last nearest sample to look for the next [m]
    # while rejoining, the carrot is REJOIN_LOOKAHEAD_M - cross-track ahead along the plan (at least the nearest
    # sample): short enough that its chord keeps the plan's own heading where a replanned plan bends away from a wall
    REJOIN_LOOKAHEAD_M = 0.15

    def __init__(self, plan: Plan, params: Params, lookahead_min: float = 0.35,
                 lookahead_time: float = 0.6) -> None:
        if not plan.ok or len(plan.points) == 0:
            raise ValueError(f"plan: cannot track a failed plan ({plan.reason}: {plan.detail})")
        self.plan = plan
        self.params = params
        self.lookahead_min = lookahead_min
        self.lookahead_time = lookahead_time
        self.index = 0
        self._ds = max(float(np.median(np.diff(plan.s))) if len(plan.s) > 1 else 0.05, 1e-6)

    def step(self, model: RobotModel, x: np.ndarray, rejoin: bool = False) -> TrackPoint:  # x [n]
        """u_ref towards the carrot. `rejoin` (a planar robot whose perception rows a stall released,
        shared.safety.filter.StallRelease): the carrot comes back to REJOIN_LOOKAHEAD_M - cross-track ahead,
        at least the nearest sample, so that a unicycle pushed off the route towards an obstacle heads
        back to it instead of cutting across (docs/design/perception.md, the unicycle paragraph)."""
        pts, s, speed = self.plan.points, self.plan.s, self.plan.speed
        p = model.position(x)
        hi = min(len(pts), self.index + int(self.WINDOW_M / self._ds) + 1)
        d = np.linalg.norm(pts[self.index:hi] - p, axis=1)
        self.index += int(np.argmin(d))
        i = self.index
        v_now = cast(RelativeDegree2, model).position_velocity(x) if model.position_relative_degree == 2 else None
        speed_now = math.hypot(*v_now.tolist()) if v_now is not None else self.params.v_max
        cross = math.hypot(*(pts[i] - p).tolist())
        look = self.lookahead_min + self.lookahead_time * speed_now
        if rejoin and v_now is None:
            look = max(0.0, self.REJOIN_LOOKAHEAD_M - cross)
        j = min(int(np.searchsorted(s, s[i] + look)), len(pts) - 1)
        carrot = pts[j]
        remaining = float(s[-1] - s[i])
        prm = self.params
        if v_now is not None:
            to_c = carrot - p
            dist = math.hypot(*to_c.tolist())
            # the plan's speed a little ahead (it slows before curves), and never faster than
            # a stop at the carrot allows when the carrot is the goal
            v_plan = float(speed[min(i + 2, len(speed) - 1)])
            if j == len(pts) - 1:
                v_plan = min(v_plan, prm.kp * dist, math.sqrt(2.0 * 0.5 * prm.a_max * dist))
            v_des = (v_plan / dist) * to_c if dist > 1e-9 else np.zeros(3)
            # the velocity error times kd as p'' (the box clips it); a drone also turns its camera
            # towards the carrot (shared.safety.nominal.accel_input)
            u = accel_input(model, x, prm.kd * (v_des - v_now), prm, look=to_c)
        else:
            u = unicycle_goto(x, carrot, prm)
            u[0] = min(u[0], float(speed[min(i + 2, len(speed) - 1)]) + 0.05)
            if j == len(pts) - 1:
                u = unicycle_goto(x, pts[-1], prm)
        return TrackPoint(u, i, cross, remaining, carrot)
