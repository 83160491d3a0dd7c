"""The typed interfaces (shared/safety/interfaces.py) match the classes that implement them."""

from __future__ import annotations

import typing

import numpy as np

from shared.maps.splatmap import SplatMap
from shared.safety.barrier import BruteForceBarrier
from shared.safety.dynamics import DoubleIntegrator3D, Unicycle
from shared.safety.interfaces import STATUSES, Barrier, RobotModel, Status


def test_models_and_barriers_satisfy_the_protocols() -> None:
    for model in (DoubleIntegrator3D(), Unicycle()):
        assert isinstance(model, RobotModel), model
        assert model.position_relative_degree in (1, 2)
        assert hasattr(model, "position_rate" if model.position_relative_degree == 1 else "position_accel")
    m = SplatMap(means=np.zeros((1, 3), np.float32), quats=np.float32([[1, 0, 0, 0]]),
                 log_scales=np.full((1, 3), -2.0, np.float32), opacity_logits=np.zeros(1, np.float32),
                 sh_dc=np.zeros((1, 3), np.float32))
    assert isinstance(BruteForceBarrier(m, eps=0.1, beta=50.0, r_v=0.1), Barrier)


def test_status_literal_lists_every_status() -> None:
    assert set(typing.get_args(Status)) == set(STATUSES) == {"ok", "safety_infeasible", "solver_failed"}
