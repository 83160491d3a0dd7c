"""The typed interfaces (shared/safety/interfaces.py) match the classes that implement them."""

from __future__ import annotations

import typing

import numpy as np

from shared.maps.splatmap import SplatMap
from shared.safety.barrier import BruteForceBarrier
from shared.safety.dynamics import MODELS, ROBOTS, make_model
from shared.safety.interfaces import STATUSES, Barrier, RelativeDegree1, RelativeDegree2, RobotModel, Status


def test_models_and_barriers_satisfy_the_protocols() -> None:
    for name in MODELS:
        model = make_model(name)
        assert isinstance(model, RobotModel), model
        assert model.position_relative_degree in (1, 2)
        degree = RelativeDegree1 if model.position_relative_degree == 1 else RelativeDegree2
        for member in degree.__dict__.get("__annotations__", {}) | {k: v for k, v in degree.__dict__.items()
                                                                       if callable(v) and not k.startswith("_")}:
            assert hasattr(model, member), (name, member)
        assert model.planar == ROBOTS[name].planar and (model.height is not None) == model.planar
    m = SplatMap(means=np.zeros((1, 3), np.float32), quats=np.float32([[1, 0, 0, 0]]),
                 log_scales=np.full((1, 3), -2.0, np.float32), opacity_logits=np.zeros(1, np.float32),
                 sh_dc=np.zeros((1, 3), np.float32))
    bf = BruteForceBarrier(m, eps=0.1, beta=50.0, r_v=0.1)
    assert isinstance(bf, Barrier)
    pts = np.array([[0.3, 0.0, 0.1], [0.0, -0.5, 0.2], [1.0, 1.0, 1.0]])
    assert np.array_equal(bf.h_many(pts), [bf.h(p) for p in pts]) and bf.h_many(np.empty((0, 3))).shape == (0,)


def test_status_literal_lists_every_status() -> None:
    assert set(typing.get_args(Status)) == set(STATUSES) == {"ok", "safety_infeasible", "solver_failed"}


def test_every_registered_robot_has_a_nominal_controller_and_its_choices() -> None:
    """The registry is the one list: make_model, nominal_input and the --model choices."""
    import argparse

    from services.common import add_node_args
    from shared.params import Params
    from shared.safety.dynamics import FLEET_MODELS, nominal_input

    assert MODELS == tuple(ROBOTS) and set(MODELS) == {"double_integrator", "unicycle", "drone"}
    assert FLEET_MODELS == tuple(n for n in MODELS if make_model(n).position_relative_degree == 2)
    for name, spec in ROBOTS.items():
        model = make_model(name, height=0.7)
        assert model.name == name == spec.name and type(model) is spec.model
        assert model.height == (0.7 if spec.planar else None)
        x = model.state_from(np.array([0.0, 0.0, 0.7]))
        u = nominal_input(model, x, np.array([1.0, 0.5, 0.7]), Params())
        assert u.shape == (model.m,) and np.isfinite(u).all()
    ap = argparse.ArgumentParser()
    add_node_args(ap, model="drone")
    assert [a for a in ap._actions if a.dest == "model"][0].choices == list(MODELS)
