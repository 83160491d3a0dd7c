"""Nominal (reference) controllers u_ref: they track the goal and know nothing of obstacles.

The building blocks the robots' nominal controllers are made of; which robot uses which is
the registry's business (shared.safety.dynamics.ROBOTS, `nominal_input`).
"""

from __future__ import annotations

import math
from typing import cast

import numpy as np

from shared.params import Params
from shared.safety.interfaces import RelativeDegree2, RobotModel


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


def yaw_towards(x: np.ndarray,  # [7] drone state (p, v, psi)
                direction: np.ndarray | None,  # [3] where the camera should look (None: the velocity)
                params: Params, min_speed: float = 0.05) -> float:
    """The drone's nominal yaw rate: turn the camera towards the direction of travel
    (`direction`, default the velocity; k_heading times the heading error, clipped to
    omega_max); 0 while it is slower than `min_speed` (at rest the camera is free for the
    perception rows). The perception rows change it."""
    if float(np.linalg.norm(x[3:6])) < min_speed:
        return 0.0
    d = np.asarray(x[3:6] if direction is None else direction, dtype=np.float64)
    if float(np.hypot(d[0], d[1])) < 1e-9:
        return 0.0
    err = math.remainder(math.atan2(float(d[1]), float(d[0])) - float(x[6]), 2.0 * math.pi)
    return float(np.clip(params.k_heading * err, -params.omega_max, params.omega_max))


def accel_input(model: RobotModel, x: np.ndarray, accel: np.ndarray,  # x [n], desired p'' [3] -> u [m]
                params: Params, look: np.ndarray | None = None) -> np.ndarray:
    """The input of a position_relative_degree-2 model that gives p'' = `accel` (least squares
    on p'' = a + A u, clipped to the box); the inputs that move only its camera (a drone's yaw
    rate) from the model's `aim_camera(look)`."""
    model2 = cast(RelativeDegree2, model)
    a_f, A = model2.position_accel(x)
    b = np.asarray(accel, dtype=np.float64) - a_f
    # A with orthonormal rows (A A^T = I: the double integrator, the drone): the least-squares
    # input of least norm is A^T b; lstsq's SVD costs ~20 us of the loop's tick for the same
    u = A.T @ b if model2.accel_rows_orthonormal else np.linalg.lstsq(A, b, rcond=None)[0]
    model2.aim_camera(x, u, look, params)
    lo, hi = model.u_bounds(params)
    out: np.ndarray = np.minimum(np.maximum(u, lo), hi)  # np.clip, without its dispatch overhead
    return out
