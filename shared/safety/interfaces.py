"""The typed interfaces of the safety layer: what a robot model and a safety barrier must
provide, and the status of a filtered input.

`RobotModel` is the contract that shared/safety/dynamics.py states in prose (DoubleIntegrator3D,
Unicycle, Drone implement it); `Barrier` is what the filter and the CBF rows call on
SafetyBarrier / BruteForceBarrier (shared/safety/barrier.py). Both are structural
(`typing.Protocol`): a class satisfies them by having the members, no base class needed.

Shapes: n = state dimension, m = input dimension; x [n], u [m], positions p [3].
Imports numpy and shared.params only (no torch, no zenoh).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal, Protocol, runtime_checkable

import numpy as np

if TYPE_CHECKING:
    from shared.params import Params
    from shared.safety.barrier import BarrierValue

Status = Literal["ok", "safety_infeasible", "solver_failed"]
"""The outcome of one filtered input (FilterResult.status, QP result status)."""

STATUSES: tuple[Status, ...] = ("ok", "safety_infeasible", "solver_failed")


@runtime_checkable
class RobotModel(Protocol):
    """A control-affine robot  x' = f(x) + g(x) u  (paper eq. 1) and its outputs.

    position_relative_degree 1 (u acts on p', e.g. the unicycle) needs `position_rate`;
    2 (u acts on p'', e.g. the double integrator) needs `position_velocity` and
    `position_accel`. A model without a camera axis returns None from `heading`."""

    name: str  # "double_integrator", "unicycle", ... (shared.safety.dynamics.ROBOTS)
    n: int  # state dimension
    m: int  # input dimension
    position_relative_degree: int  # 1 or 2
    planar: bool  # True: moves in the plane z = height (a ground robot); False: in 3D

    @property
    def height(self) -> float | None:  # [m] the plane a planar model moves in; None for one that moves in 3D
        ...

    def f(self, x: np.ndarray) -> np.ndarray:  # x [n] -> drift [n]
        ...

    def g(self, x: np.ndarray) -> np.ndarray:  # x [n] -> input matrix [n, m]
        ...

    def position(self, x: np.ndarray) -> np.ndarray:  # x [n] -> p [3] (a ground robot: z = its height)
        ...

    def heading(self, x: np.ndarray) -> np.ndarray | None:  # x [n] -> unit camera axis eta [3], or None
        ...

    def heading_rate(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """eta' = c + C u: (c [3], C [3, m]), or None without a heading."""
        ...

    def step(self, x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:  # x [n], u [m] -> x(t + dt) [n]
        ...

    def u_bounds(self, params: Params) -> tuple[np.ndarray, np.ndarray]:  # (lo [m], hi [m])
        ...

    def brake(self, x: np.ndarray, params: Params) -> np.ndarray:  # x [n] -> the braking input u [m]
        ...

    def state_from(self, position: np.ndarray, heading: float = 0.0) -> np.ndarray:  # p [3] -> x [n] at rest
        ...


class RelativeDegree1(RobotModel, Protocol):
    """A model whose input acts on p' (position_relative_degree == 1)."""

    def position_rate(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # p' = b + B u: (b [3], B [3, m])
        ...


class RelativeDegree2(RobotModel, Protocol):
    """A model whose input acts on p'' (position_relative_degree == 2)."""

    accel_rows_orthonormal: bool  # position_accel's A has A A^T = I (accel_input then takes A^T b)

    def position_velocity(self, x: np.ndarray) -> np.ndarray:  # x [n] -> p' [3]
        ...

    def position_accel(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # p'' = a + A u: (a [3], A [3, m])
        ...

    def stopped(self, x: np.ndarray) -> np.ndarray:  # x [n] -> the same state with zero velocity [n]
        ...

    def aim_camera(self, x: np.ndarray, u: np.ndarray, look: np.ndarray | None, params: Params) -> None:
        """Set, in u [m] in place, the inputs that move only the camera, towards `look` [3] (None:
        the direction of travel); a model without such inputs leaves u as it is."""
        ...


@runtime_checkable
class Barrier(Protocol):
    """The safety barrier h_s(p) of a map (paper eq. 5-7): its value with derivatives, its
    value alone (at one point, and at many: the backup row's samples in one call), and the
    smallest risk margin rho over the splats at many points."""

    def evaluate(self, p: np.ndarray) -> BarrierValue:  # p [3] -> h, grad [3], hess [3, 3], rho_min, ...
        ...

    def h(self, p: np.ndarray) -> float:  # p [3] -> h_s(p) [m]
        ...

    def h_many(self, points: np.ndarray) -> np.ndarray:  # points [K, 3] -> h_s at each [K] [m], as h() each
        ...

    def risk_min(self, points: np.ndarray) -> np.ndarray:  # points [K, 3] -> min_i rho_i [K] [m]
        ...
