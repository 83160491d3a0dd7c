"""shared.safety.nominal.accel_input: the closed form A^T b that models flagged
`accel_rows_orthonormal` take equals the least-squares input it replaced, and the flag is true
of those models' A (so it cannot claim a shortcut the model does not have)."""

import numpy as np
import pytest

from shared.params import Params
from shared.safety.dynamics import make_model
from shared.safety.nominal import accel_input

PRM = Params()


def _lstsq_input(model, x, accel, params):
    """The reference: least squares on p'' = a + A u, the drone's yaw rate as accel_input sets it,
    clipped to the box."""
    a_f, A = model.position_accel(x)
    u = np.linalg.lstsq(A, accel - a_f, rcond=None)[0]
    if model.name == "drone":
        u[3] = accel_input(model, x, accel, params)[3]
    lo, hi = model.u_bounds(params)
    return np.clip(u, lo, hi)


@pytest.mark.parametrize("name", ["double_integrator", "drone"])
def test_flagged_models_have_orthonormal_rows_and_match_lstsq(name):
    model = make_model(name)
    assert model.accel_rows_orthonormal
    rng = np.random.default_rng(3)
    for _ in range(200):
        x = model.state_from(rng.normal(size=3), heading=float(rng.uniform(-3, 3)))
        x[3:6] = rng.normal(size=3)
        _, A = model.position_accel(x)
        np.testing.assert_allclose(A @ A.T, np.eye(3), atol=1e-15)
        accel = rng.normal(scale=2.0, size=3)  # some beyond the box: the clip is compared too
        np.testing.assert_allclose(accel_input(model, x, accel, PRM), _lstsq_input(model, x, accel, PRM),
                                   atol=1e-12)


def test_a_model_without_the_flag_takes_lstsq():
    class Skewed:  # p'' = A u with A's rows not orthonormal: least squares, not A^T b
        name = "skewed"
        m = 3
        accel_rows_orthonormal = False

        def aim_camera(self, x, u, look, params):
            pass

        def position_accel(self, x):
            return np.zeros(3), np.array([[2.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 0.5]])

        def u_bounds(self, params):
            return np.full(3, -100.0), np.full(3, 100.0)

    model = Skewed()
    accel = np.array([1.0, -2.0, 0.25])
    u = accel_input(model, np.zeros(6), accel, PRM)
    np.testing.assert_allclose(model.position_accel(None)[1] @ u, accel, atol=1e-12)
