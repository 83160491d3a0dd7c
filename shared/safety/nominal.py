"""Nominal (reference) controllers u_ref: they track the goal and know nothing of obstacles."""

from __future__ import annotations

import math

import numpy as np

from shared.params import Params
from shared.safety.interfaces import RobotModel


def pd_double_integrator(x: np.ndarray,  # [6] (p, v)
                         goal: np.ndarray,  # [3]
                         params: Params,
                         goal_velocity: np.ndarray | None = None) -> np.ndarray:  # [3] -> u [3]
    """SAFER-Splat's PD tracker (docs/references.md §2), speeds and accelerations clipped:

    v_des = clip(kp (g - p), +-v_max) + kd_v (v_goal - v),   u = clip(kd (v_des - v), +-u_max)
    """
    p, v = x[0:3], x[3:6]
    v_goal = np.zeros(3) if goal_velocity is None else goal_velocity
    v_des = np.clip(params.kp * (np.asarray(goal) - p), -params.v_max, params.v_max) + (v_goal - v)
    u: np.ndarray = np.clip(params.kd * (v_des - v), -params.u_max_accel, params.u_max_accel)
    return u


def unicycle_goto(x: np.ndarray, goal: np.ndarray, params: Params) -> np.ndarray:  # x [3], goal [2+] -> (v, omega)
    """Turn toward the goal, drive with a speed that fades when it points away."""
    dx, dy = float(goal[0] - x[0]), float(goal[1] - x[1])
    dist = math.hypot(dx, dy)
    err = math.atan2(math.sin(math.atan2(dy, dx) - x[2]), math.cos(math.atan2(dy, dx) - x[2]))
    v = min(params.v_max, params.kp * dist) * max(0.0, math.cos(err))
    w = float(np.clip(params.k_heading * err, -params.omega_max, params.omega_max))
    return np.array([v, w])


def nominal_input(model: RobotModel, x: np.ndarray, goal: np.ndarray,  # x [n], goal [3] -> u_ref [m]
                  params: Params) -> np.ndarray:
    if model.name == "double_integrator":
        return pd_double_integrator(x, goal, params)
    if model.name == "unicycle":
        return unicycle_goto(x, goal, params)
    raise ValueError(f"model: no nominal controller for {model.name!r}")
