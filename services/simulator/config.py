"""The simulator's configuration (`SimulatorConfig`, checked on construction): the model and its
initial state, the rate, the ground-truth map, contact, braking and command-hold settings, the
observations and the transport. Imported by the simulator's other modules."""

from __future__ import annotations

import math
from dataclasses import dataclass

from services.common import NodeConfig
from shared.maps.source import MapSource
from shared.params import Params
from shared.safety.dynamics import MODELS, make_model
from shared.safety.ellipsoid import DEFAULT_K_SIGMA
from shared.wire.node import MONITOR_HZ

_P = Params()


@dataclass(frozen=True)
class SimulatorConfig(NodeConfig):  # connect, robot
    model: str = "double_integrator"
    height: float = 0.5  # unicycle sensing height [m]
    position: tuple[float, float, float] = (0.0, 0.0, 0.5)
    heading: float = 0.0  # unicycle heading [rad]
    x0: tuple[float, ...] | None = None  # full initial state (overrides position/heading)
    rate_hz: float = _P.control_hz
    map: MapSource | None = None  # ground truth; None: no contact checks
    r_v: float = _P.r_v  # robot ball radius for contact [m]
    k_sigma: float = DEFAULT_K_SIGMA
    command_max_age_s: float = _P.command_max_age_s
    # a command is held at most this many periods (then the robot brakes): the safety row
    # covers one zero-order-hold period within h_margin; a command computed for x_k and held
    # for 0.2 s (10 periods at 50 Hz) on a busy machine let a fleet robot graze floaters
    command_hold_periods: float = 2.5
    a_max: float = _P.a_max  # braking deceleration [m/s^2]
    u_max_accel: float = _P.u_max_accel
    rest_speed: float = 1e-3  # braking below this speed [m/s] ends at rest (v = 0 exactly)
    realtime: bool = True
    max_ticks: int | None = None  # stop after this many ticks (None: run until stopped)
    obs_hz: float = 0.0  # ground-truth observation rate [Hz]; 0: no observations
    obs_width: int = 64
    obs_height: int = 48
    obs_fov_x_deg: float = 60.0
    prefix: str = "splatpilot"
    zenoh_config_file: str | None = None
    state_file: str | None = None  # the last published state (StateFile: two checksummed slots); resumed at start
    state_max_age_s: float = 120.0  # an older state file is not resumed (resume.check_resume)
    v_max: float = _P.v_max  # the nominal's speed clip: a resumed state faster than resume.max_speed(v_max) is held
    monitor_hz: float = MONITOR_HZ  # states also copied to sim/state_slow once per 1/hz slot (0: none)

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise ValueError(f"model: expected one of {sorted(MODELS)}, got {self.model!r}")
        if not (math.isfinite(self.rate_hz) and 0 < self.rate_hz <= 10_000):
            raise ValueError(f"rate_hz: expected a number in (0, 10000], got {self.rate_hz}")
        if not (math.isfinite(self.r_v) and self.r_v >= 0):
            raise ValueError(f"r_v: expected a number >= 0, got {self.r_v}")
        if not self.monitor_hz >= 0:
            raise ValueError(f"monitor_hz: expected a number >= 0, got {self.monitor_hz}")
        if not (math.isfinite(self.rest_speed) and self.rest_speed >= 0):
            raise ValueError(f"rest_speed: expected a number >= 0, got {self.rest_speed}")
        if not (math.isfinite(self.command_max_age_s) and self.command_max_age_s > 0):
            raise ValueError(f"command_max_age_s: expected a positive number, got {self.command_max_age_s}")
        if not (math.isfinite(self.command_hold_periods) and self.command_hold_periods >= 1):
            raise ValueError(f"command_hold_periods: expected a number >= 1, got {self.command_hold_periods}")
        if len(self.position) != 3 or not all(math.isfinite(v) for v in self.position):
            raise ValueError(f"position: expected 3 finite numbers, got {list(self.position)}")
        if not (math.isfinite(self.obs_hz) and 0 <= self.obs_hz <= 100):
            raise ValueError(f"obs_hz: expected a number in [0, 100], got {self.obs_hz}")
        if not (math.isfinite(self.state_max_age_s) and self.state_max_age_s > 0):
            raise ValueError(f"state_max_age_s: expected a positive number, got {self.state_max_age_s}")
        if not (math.isfinite(self.v_max) and self.v_max > 0):
            raise ValueError(f"v_max: expected a positive number, got {self.v_max}")
        if self.max_ticks is not None and self.max_ticks < 0:
            raise ValueError(f"max_ticks: expected >= 0, got {self.max_ticks}")
        self.params()  # validates a_max, u_max_accel

    def command_hold_s(self) -> float:
        """How long a command is applied at most: command_max_age_s, and no more than
        command_hold_periods periods."""
        return min(self.command_max_age_s, self.command_hold_periods / self.rate_hz)

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz

    def params(self) -> Params:
        return Params(a_max=self.a_max, u_max_accel=self.u_max_accel, r_v=self.r_v,
                      command_max_age_s=self.command_max_age_s)

    def make_model(self):
        return make_model(self.model, height=self.height)
