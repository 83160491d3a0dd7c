"""The perception rows of the conflict-aware QP (paper eq. 20-21): turn the heading towards information.

Any model with a heading eta (eta' = c + C u) gets two relaxed rows from the EIG service's directions:
    h_pi  = <eta, d_pi> - cos(phi_max),  alpha_pi  = (1 + exp(-tau |grad I| / I)) h_pi
    h_eta = <eta, d_eta> - cos(phi_max), alpha_eta = k_eta h_eta
    d_pi^T C u + delta_pi >= -d_pi^T c - gamma_pi alpha_pi(h_pi)   (and likewise for eta)
The safety rows are in shared.safety.cbf; the QP that weighs them is shared.safety.qp.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import cast

import numpy as np

from shared.params import Params
from shared.safety.cbf import Row
from shared.safety.interfaces import RobotModel


@dataclass(frozen=True)
class Directions:
    """Perception directions from the EIG service (world frame, unit vectors)."""
    d_pi: np.ndarray  # [3] spatial information-ascent direction
    d_eta: np.ndarray  # [3] heading of steepest EIG ascent
    grad_norm: float  # |grad_pi I|
    eig: float = math.nan  # I at the current pose; when finite and > 0 the rows use |grad I| / I

    @property
    def grad_rel(self) -> float:
        """The gradient the adaptive gain reads: |grad_pi I| / I [1/m] when I is known (the EIG's
        scale, 1e4-1e5 on the Case II scenes, drops out, so tau [m] matters), else |grad_pi I|."""
        if math.isfinite(self.eig) and self.eig > 0.0:
            return self.grad_norm / self.eig
        return self.grad_norm


TURN_FLOOR = 0.1  # share of |C| below which a perception row has lost its turn authority


def turn_direction(d: np.ndarray, C: np.ndarray, h: float) -> np.ndarray:  # d [3], C [3, m] -> [3]
    """The direction whose row is built: d, or, where h < 0 and d^T C has lost its authority
    (d behind the camera, |d^T C| -> 0), d tilted towards a turn: d + s lam TURN_FLOOR w, with w
    the unit heading rate of the input with most turn authority, s the sign of d^T C on it (+1,
    a left turn, when 0) and lam = 1 - |d^T C| / (TURN_FLOOR |C|) (0 at the floor: continuous).
    The row then asks for that turn; h keeps its value (docs/design/maths.md)."""
    scale = float(np.linalg.norm(C))
    coef = d @ C
    if h >= 0.0 or scale == 0.0:
        return d
    lam = 1.0 - float(np.linalg.norm(coef)) / (TURN_FLOOR * scale)
    if lam <= 0.0:
        return d
    j = int(np.argmax(np.linalg.norm(C, axis=0)))
    w = C[:, j] / float(np.linalg.norm(C[:, j]))
    sign = -1.0 if coef[j] < 0.0 else 1.0
    out: np.ndarray = d + sign * lam * TURN_FLOOR * w
    return out


def perception_rows(model: RobotModel, x: np.ndarray,  # x [n]
                    dirs: Directions, params: Params) -> tuple[Row, Row]:
    """The two perception rows. d_pi and d_eta are taken as constant over a tick (their rate
    <eta, d'> is bounded in docs/design/maths.md); a direction behind the camera turns by
    `turn_direction`."""
    eta = model.heading(x)
    if eta is None:
        raise ValueError(f"model {model.name!r} has no heading: perception rows need one")
    c, C = cast(tuple[np.ndarray, np.ndarray], model.heading_rate(x))  # a model with a heading has its rate
    h_pi = float(eta @ dirs.d_pi) - math.cos(params.phi_max)
    alpha_pi = (1.0 + math.exp(-params.tau * dirs.grad_rel)) * h_pi
    d_pi = turn_direction(dirs.d_pi, C, h_pi)
    row_pi = Row(d_pi @ C, float(-d_pi @ c - params.gamma_pi * alpha_pi), h_pi)
    # the cone of h_pi around d_eta too: <eta, d_eta> alone is >= cos(largest heading offset) > 0
    # with a sampled d_eta and never binds; with the cone it binds when the best heading is more
    # than phi_max away (docs/design/maths.md)
    h_eta = float(eta @ dirs.d_eta) - math.cos(params.phi_max)
    d_eta = turn_direction(dirs.d_eta, C, h_eta)
    row_eta = Row(d_eta @ C, float(-d_eta @ c - params.gamma_eta * params.k_eta * h_eta), h_eta)
    return row_pi, row_eta
