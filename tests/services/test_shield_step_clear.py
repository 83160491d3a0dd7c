"""The controller takes a "clear" from the safety service only for an answer inside the input box
(services.controller.shielding.shield_step): the box is what "clear" was bounded over. An answer outside
it, or with a NaN, is checked, and with no barrier to check it with, the robot brakes."""

import math

import numpy as np
import pytest

from services.controller.shielding import shield_step
from shared.params import Params
from shared.safety.dynamics import make_model

PRM = Params()
TERMS = {"safety_mode": "backup", "shield": "clear", "params_version": 0, "h_bk": 0.1, "h_cert": 0.1,
         "map_version": 1, "hold_s": 0.02}


def _step(model, u: np.ndarray) -> tuple[np.ndarray, str, bool, bool]:
    x = model.state_from(np.zeros(3), 0.0)
    x[3] = 0.5  # moving: braking is not "u = 0"
    return shield_step(model, x, u, "ok", TERMS, PRM, lambda v: PRM if v == 0 else None, lambda v, p: None)


@pytest.mark.parametrize("model_name", ["double_integrator", "drone"])
def test_clear_passes_an_answer_inside_the_box_untouched(model_name):
    model = make_model(model_name)
    lo, hi = model.u_bounds(PRM)
    for u in (lo.copy(), hi.copy(), 0.5 * (lo + hi), lo - 0.5e-9, hi + 0.5e-9):
        out, status, braked, checked = _step(model, u)
        assert status == "ok" and not braked and not checked and out is u


@pytest.mark.parametrize("model_name", ["double_integrator", "drone"])
def test_clear_outside_the_box_or_nan_is_checked_and_brakes_without_a_barrier(model_name):
    model = make_model(model_name)
    lo, hi = model.u_bounds(PRM)
    x = model.state_from(np.zeros(3), 0.0)
    x[3] = 0.5
    for i in range(model.m):
        for bad in (hi[i] + 2e-9, lo[i] - 2e-9, math.nan):
            u = 0.5 * (lo + hi)
            u[i] = bad
            out, status, braked, checked = _step(model, u)
            assert status == "brake_shield_unchecked", (i, bad)
            assert np.array_equal(out, model.brake(x, PRM)), (i, bad)
