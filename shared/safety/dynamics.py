"""Control-affine robot models  x' = f(x) + g(x) u  (paper eq. 1), with their outputs.

A model gives what the barrier rows need, nothing more:

- `position(x)`: pi(x) in R^3 (a ground robot reports its fixed sensing height as z);
- `position_relative_degree`: 1 if u acts on p' (unicycle), 2 if on p'' (double integrator);
- degree 1: `position_rate(x) -> (b, B)` with p' = b + B u;
- degree 2: `position_velocity(x)` = p', `position_accel(x) -> (a, A)` with p'' = a + A u, and
  `stopped(x)`: x with zero velocity (the simulator's brake to rest);
- `heading(x)`: eta(x), the unit camera axis, or None when the model has none;
- `heading_rate(x) -> (c, C)` with eta' = c + C u;
- `step(x, u, dt)`: the integrator the simulator and the experiments use;
- `u_bounds(params)`: the input box;
- `planar`, `height`: whether it moves in the plane z = height (a ground robot), and that height.

`ROBOTS` at the end is the one registry of robots: each model class with its nominal
controller. `MODELS`, `make_model`, `nominal_input` and every `--model` choice of the services
and deploy derive from it, so adding a robot is one class (and its nominal controller) here,
one `ROBOTS` entry, and a test (CONTRIBUTING.md, "Adding a robot model").
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import cast

import numpy as np

from shared.params import Params
from shared.safety.interfaces import RobotModel
from shared.safety.nominal import accel_input, pd_double_integrator, unicycle_goto, yaw_towards


def _frozen(a: np.ndarray) -> np.ndarray:
    """a, read-only: a model's constant matrices and input boxes are shared between calls (the filter
    asks for them several times a tick), so a caller that writes into one fails instead of changing it."""
    a.setflags(write=False)
    return a


def _box(cache: dict[tuple[float, ...], tuple[np.ndarray, np.ndarray]], lo: tuple[float, ...],
         hi: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    """The input box (lo [m], hi [m]) as read-only arrays, made once per distinct bounds."""
    key = lo + hi
    got = cache.get(key)
    if got is None:
        if len(cache) > 64:  # a sweep over many params: keep the cache bounded
            cache.clear()
        got = cache[key] = (_frozen(np.array(lo, dtype=np.float64)), _frozen(np.array(hi, dtype=np.float64)))
    return got


class DoubleIntegrator3D:
    """x = [p (3), v (3)], u = a (3):  p' = v,  v' = u   (paper eq. 17, Case I)."""

    name = "double_integrator"
    planar = False
    height = None  # moves in 3D
    n, m = 6, 3
    position_relative_degree = 2
    accel_rows_orthonormal = True  # position_accel's A A^T = I (shared.safety.nominal.accel_input)

    def f(self, x: np.ndarray) -> np.ndarray:
        return np.concatenate([x[3:6], np.zeros(3)])

    def g(self, x: np.ndarray) -> np.ndarray:
        return np.vstack([np.zeros((3, 3)), np.eye(3)])

    def position(self, x: np.ndarray) -> np.ndarray:
        return x[0:3]

    def position_velocity(self, x: np.ndarray) -> np.ndarray:
        return x[3:6]

    _A_F = _frozen(np.zeros(3))  # p'' = a_f + A u: constant (read-only, shared by every call)
    _A = _frozen(np.eye(3))
    _BOXES: dict[tuple[float, ...], tuple[np.ndarray, np.ndarray]] = {}

    def position_accel(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self._A_F, self._A

    def heading(self, x: np.ndarray) -> np.ndarray | None:
        return None  # a point mass has no camera axis: no perception rows

    def heading_rate(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        return None

    def step(self, x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
        # exact for piecewise-constant acceleration (zero-order hold); on floats, numpy's
        # p + v dt + 0.5 u dt dt term by term in the same order (the same values, bitwise)
        px, py, pz, vx, vy, vz = x[0:6].tolist()
        ax, ay, az = np.asarray(u, dtype=np.float64).tolist()
        return np.array([px + vx * dt + 0.5 * ax * dt * dt, py + vy * dt + 0.5 * ay * dt * dt,
                         pz + vz * dt + 0.5 * az * dt * dt, vx + ax * dt, vy + ay * dt, vz + az * dt])

    def u_bounds(self, params: Params) -> tuple[np.ndarray, np.ndarray]:
        a = float(params.u_max_accel)
        return _box(self._BOXES, (-a, -a, -a), (a, a, a))

    BRAKE_TAU = 0.1  # [s] below a_max * tau the brake is linear in v, so it stops without chatter

    def brake(self, x: np.ndarray, params: Params) -> np.ndarray:
        """Decelerate at a_max against the velocity (linear near rest), within the box."""
        v = x[3:6]
        speed = math.sqrt(float(v.dot(v)))  # = np.linalg.norm(v), bitwise, without its dispatch
        if speed < 1e-12:
            return np.zeros(3)
        a = float(params.u_max_accel)
        k = min(params.a_max / speed, 1.0 / self.BRAKE_TAU)
        # np.minimum(np.maximum(-v k, -a), a) on floats (a NaN stays NaN, as numpy's): the same values
        out = []
        for c in (-vi * k for vi in v.tolist()):
            c = -a if -a > c else c
            out.append(a if a < c else c)
        return np.array(out)

    def stopped(self, x: np.ndarray) -> np.ndarray:
        """x with zero velocity."""
        y = np.array(x, dtype=np.float64)
        y[3:6] = 0.0
        return y

    def state_from(self, position: np.ndarray, heading: float = 0.0) -> np.ndarray:
        return np.concatenate([np.asarray(position, dtype=np.float64), np.zeros(3)])

    def aim_camera(self, x: np.ndarray, u: np.ndarray, look: np.ndarray | None, params: Params) -> None:
        """No camera axis: nothing to aim (shared.safety.nominal.accel_input)."""


def double_integrator_nominal(model: RobotModel, x: np.ndarray, goal: np.ndarray,  # x [6], goal [3]
                              params: Params) -> np.ndarray:  # -> u_ref [3]
    """SAFER-Splat's PD tracker (shared.safety.nominal.pd_double_integrator)."""
    return pd_double_integrator(x, goal, params)


class Drone:
    """x = [p (3), v (3), psi], u = [a (3), omega]:  p' = v,  v' = a,  psi' = omega.

    A 3D double integrator with a yaw-only camera gimbal: the camera axis
    eta = (cos psi, sin psi, 0) is independent of the direction of motion. The safety row
    acts on the acceleration (position_relative_degree 2: the same rows as the double
    integrator, A = [I 0]); the perception rows act on the yaw rate only
    (eta' = C u with C nonzero in the omega column), so perception and motion do not
    compete for one heading as they do on the unicycle.
    """

    name = "drone"
    planar = False
    height = None  # moves in 3D
    n, m = 7, 4
    position_relative_degree = 2
    accel_rows_orthonormal = True  # position_accel's A A^T = I (shared.safety.nominal.accel_input)

    _A = _frozen(np.hstack([np.eye(3), np.zeros((3, 1))]))  # p'' = A u (read-only, shared by every call)
    _A_F = _frozen(np.zeros(3))
    _BOXES: dict[tuple[float, ...], tuple[np.ndarray, np.ndarray]] = {}
    _DI = DoubleIntegrator3D()  # its brake

    def f(self, x: np.ndarray) -> np.ndarray:
        return np.concatenate([x[3:6], np.zeros(4)])

    def g(self, x: np.ndarray) -> np.ndarray:
        G = np.zeros((7, 4))
        G[3:6, 0:3] = np.eye(3)
        G[6, 3] = 1.0
        return G

    def position(self, x: np.ndarray) -> np.ndarray:
        return x[0:3]

    def position_velocity(self, x: np.ndarray) -> np.ndarray:
        return x[3:6]

    def position_accel(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self._A_F, self._A

    def heading(self, x: np.ndarray) -> np.ndarray:
        return np.array([math.cos(x[6]), math.sin(x[6]), 0.0])

    def heading_rate(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # eta' = (-sin psi, cos psi, 0) omega: only the omega column
        C = np.zeros((3, 4))
        C[0, 3], C[1, 3] = -math.sin(x[6]), math.cos(x[6])
        return np.zeros(3), C

    def step(self, x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
        # exact for piecewise-constant input (zero-order hold); yaw wrapped to (-pi, pi]
        px, py, pz, vx, vy, vz, yaw = x[0:7].tolist()
        ax, ay, az, omega = np.asarray(u, dtype=np.float64).tolist()
        psi = yaw + omega * dt
        psi = math.atan2(math.sin(psi), math.cos(psi))
        return np.array([px + vx * dt + 0.5 * ax * dt * dt, py + vy * dt + 0.5 * ay * dt * dt,
                         pz + vz * dt + 0.5 * az * dt * dt, vx + ax * dt, vy + ay * dt, vz + az * dt, psi])

    def u_bounds(self, params: Params) -> tuple[np.ndarray, np.ndarray]:
        a, w = float(params.u_max_accel), float(params.omega_max)
        return _box(self._BOXES, (-a, -a, -a, -w), (a, a, a, w))

    def brake(self, x: np.ndarray, params: Params) -> np.ndarray:
        """Decelerate as the double integrator does (a_max against v, linear near rest); yaw rate 0."""
        return np.concatenate([self._DI.brake(x[0:6], params), [0.0]])

    def stopped(self, x: np.ndarray) -> np.ndarray:
        """x with zero velocity (position and yaw kept)."""
        y = np.array(x, dtype=np.float64)
        y[3:6] = 0.0
        return y

    def state_from(self, position: np.ndarray, heading: float = 0.0) -> np.ndarray:
        return np.concatenate([np.asarray(position, dtype=np.float64), np.zeros(3), [float(heading)]])

    def aim_camera(self, x: np.ndarray, u: np.ndarray, look: np.ndarray | None, params: Params) -> None:
        """u[3], the yaw rate, turns the camera towards `look` (shared.safety.nominal.yaw_towards)."""
        u[3] = yaw_towards(x, look, params)


def drone_nominal(model: RobotModel, x: np.ndarray, goal: np.ndarray,  # x [7], goal [3]
                  params: Params) -> np.ndarray:  # -> u_ref [4]
    """The double integrator's PD on the position, the camera yawed towards the goal."""
    acc = pd_double_integrator(x[0:6], goal, params)
    return accel_input(model, x, acc, params, look=np.asarray(goal, dtype=np.float64) - x[0:3])


class Unicycle:
    """x = [px, py, theta], u = [v, omega]:  p' = v (cos th, sin th), th' = omega (eq. 18).

    The robot moves in the plane z = `height` (its sensing height); eta = (cos th, sin th, 0).
    """

    name = "unicycle"
    planar = True  # moves in the plane z = height
    n, m = 3, 2
    position_relative_degree = 1

    def __init__(self, height: float = 0.5) -> None:
        if not math.isfinite(height):
            raise ValueError(f"height: expected a finite number, got {height}")
        self.height = float(height)

    def f(self, x: np.ndarray) -> np.ndarray:
        return np.zeros(3)

    def g(self, x: np.ndarray) -> np.ndarray:
        c, s = math.cos(x[2]), math.sin(x[2])
        return np.array([[c, 0.0], [s, 0.0], [0.0, 1.0]])

    def position(self, x: np.ndarray) -> np.ndarray:
        return np.array([x[0], x[1], self.height])

    def position_rate(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c, s = math.cos(x[2]), math.sin(x[2])
        return np.zeros(3), np.array([[c, 0.0], [s, 0.0], [0.0, 0.0]])

    def heading(self, x: np.ndarray) -> np.ndarray:
        return np.array([math.cos(x[2]), math.sin(x[2]), 0.0])

    def heading_rate(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # eta' = J eta * omega, J eta = (-sin th, cos th) (Lemma 2)
        return np.zeros(3), np.array([[0.0, -math.sin(x[2])], [0.0, math.cos(x[2])], [0.0, 0.0]])

    def step(self, x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
        # exact arc for constant (v, omega) over dt
        v, w = float(u[0]), float(u[1])
        th = x[2]
        if abs(w) < 1e-9:
            dx, dy = v * dt * math.cos(th + 0.5 * w * dt), v * dt * math.sin(th + 0.5 * w * dt)
        else:
            dx = v / w * (math.sin(th + w * dt) - math.sin(th))
            dy = -v / w * (math.cos(th + w * dt) - math.cos(th))
        th2 = math.atan2(math.sin(th + w * dt), math.cos(th + w * dt))
        return np.array([x[0] + dx, x[1] + dy, th2])

    _BOXES: dict[tuple[float, ...], tuple[np.ndarray, np.ndarray]] = {}

    def u_bounds(self, params: Params) -> tuple[np.ndarray, np.ndarray]:
        w = float(params.omega_max)
        return _box(self._BOXES, (float(params.v_min), -w), (float(params.v_max), w))

    def brake(self, x: np.ndarray, params: Params) -> np.ndarray:
        """Stop: a kinematic robot halts at once."""
        return np.zeros(2)

    def state_from(self, position: np.ndarray, heading: float = 0.0) -> np.ndarray:
        return np.array([position[0], position[1], heading], dtype=np.float64)


def unicycle_nominal(model: RobotModel, x: np.ndarray, goal: np.ndarray,  # x [3], goal [2+]
                     params: Params) -> np.ndarray:  # -> u_ref (v, omega)
    """Turn toward the goal, drive (shared.safety.nominal.unicycle_goto)."""
    return unicycle_goto(x, goal, params)


# ---------------------------------------------------------------------------- the registry

NominalController = Callable[[RobotModel, np.ndarray, np.ndarray, Params], np.ndarray]
"""(model, x [n], goal [3], params) -> u_ref [m]: tracks the goal, knows nothing of obstacles."""


@dataclass(frozen=True)
class RobotSpec:
    """One robot of the registry: its model class and its nominal controller. The name and the
    planar flag are the class's own (`name`, `planar`), read from it, not repeated here."""
    model: type[RobotModel]
    nominal: NominalController

    @property
    def name(self) -> str:
        return self.model.name

    @property
    def planar(self) -> bool:
        """True: the model moves in the plane z = height, and make_model passes the height."""
        return self.model.planar


ROBOTS: dict[str, RobotSpec] = {spec.name: spec for spec in (
    RobotSpec(DoubleIntegrator3D, double_integrator_nominal),
    RobotSpec(Unicycle, unicycle_nominal),
    RobotSpec(Drone, drone_nominal),
)}
"""Every robot model by name: the one list that --model choices, make_model and nominal_input read."""

MODELS: tuple[str, ...] = tuple(ROBOTS)  # the model names, in registry order
# the models whose input acts on p'' (relative degree 2): what a fleet's pair rows need
# (shared.safety.fleet), so the fleet's --model choices
FLEET_MODELS: tuple[str, ...] = tuple(name for name, spec in ROBOTS.items()
                                      if spec.model.position_relative_degree == 2)


def make_model(name: str, height: float | None = None) -> RobotModel:
    """The model called `name`; `height` is the plane a planar model moves in (models that
    move in 3D have none and ignore it)."""
    spec = ROBOTS.get(name)
    if spec is None:
        raise ValueError(f"model: expected one of {sorted(ROBOTS)}, got {name!r}")
    if height is not None and spec.planar:
        return cast(Callable[..., RobotModel], spec.model)(height=height)
    return spec.model()


def nominal_input(model: RobotModel, x: np.ndarray, goal: np.ndarray,  # x [n], goal [3] -> u_ref [m]
                  params: Params) -> np.ndarray:
    """The nominal input of `model` towards `goal`: its registered controller (ROBOTS)."""
    spec = ROBOTS.get(model.name)
    if spec is None:
        raise ValueError(f"model: no nominal controller for {model.name!r}")
    return spec.nominal(model, x, goal, params)
