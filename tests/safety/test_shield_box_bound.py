"""Issue 29, the split loop's skip test: the safety service bounds the shield over the WHOLE input box
(shared.safety.backup_shield.shift_bound, shield_clear), so the controller runs the exact shield only
where some input could make it fire.

shift_bound must be an upper bound of segment_shift (the D of the shield's own skip test) for every
input of the box: checked by brute force over sampled inputs (the box's vertices among them) on
states of several maps, the issue's point-splat layouts included; and where shield_clear says
"clear", the exact shield must leave every sampled input alone."""

import numpy as np
import pytest

from benchmarks.adversarial import between_samples_layout, two_minima_layout
from shared.maps.scenes import make_scene
from shared.params import Params
from shared.safety.backup_shield import (
    SHIELD_MODES,
    quick_shift_bound,
    segment_shift,
    shield,
    shield_clear,
    shift_bound,
)
from shared.safety.barrier import SafetyBarrier
from shared.safety.cbf import safety_terms
from shared.safety.dynamics import make_model

PRM = Params()
DT = 1.0 / PRM.control_hz
A_BRAKE = min(PRM.a_max, PRM.u_max_accel)


def _inputs(model, rng: np.random.Generator, n: int) -> np.ndarray:  # -> [n + 2^m, m]
    lo, hi = model.u_bounds(PRM)
    m = model.m
    corners = np.array([[hi[i] if (k >> i) & 1 else lo[i] for i in range(m)] for k in range(1 << m)])
    return np.vstack([corners, rng.uniform(lo, hi, size=(n, m))])


def _states(model, rng: np.random.Generator, centres: np.ndarray, n: int) -> list[np.ndarray]:
    out = []
    for k in range(n):
        x = np.array(model.state_from(centres[k % len(centres)] + rng.normal(scale=0.3, size=3), 0.0))
        speed = float(rng.choice([0.0, 1e-4, 0.05, 0.5, 1.2, 3.0, 6.0]))
        x[3:6] = rng.normal(size=3)
        x[3:6] *= speed / max(float(np.linalg.norm(x[3:6])), 1e-12)
        out.append(x)
    return out


def _maps() -> list[tuple[str, object, np.ndarray]]:
    out = []
    for v0 in (1.2, 3.0):
        sm, x0 = two_minima_layout(v0, PRM)
        out.append((f"two_minima_{v0}", sm, x0))
    sm, x0 = between_samples_layout(3.0, PRM)
    out.append(("between_samples_3.0", sm, x0))
    tiny = make_scene("tiny").map
    out.append(("tiny", tiny, np.concatenate([np.asarray(tiny.means).mean(axis=0), np.zeros(3)])))
    return out


@pytest.mark.parametrize("model_name", ["double_integrator", "drone"])
def test_the_box_bound_is_an_upper_bound_of_every_inputs_shift(model_name):
    model = make_model(model_name)
    rng = np.random.default_rng(29)
    tight = 0.0
    for k in range(120):
        x = _states(model, rng, np.zeros((1, 3)), 1)[0]
        bound = shift_bound(model, x, PRM, DT)
        shifts = [segment_shift(model, x, model.step(x, u, DT), A_BRAKE) for u in _inputs(model, rng, 150)]
        assert max(shifts) <= bound + 1e-12, (k, x, max(shifts), bound)
        assert bound <= quick_shift_bound(model, x, PRM, DT) + 1e-12  # the cheap first test is looser still
        tight = max(tight, max(shifts) / bound)
    assert tight > 0.95  # and not a loose one: some state's worst input comes close to it


def test_clear_means_the_exact_shield_passes_every_input_and_check_occurs():
    model = make_model("double_integrator")
    rng = np.random.default_rng(7)
    seen = {"clear": 0, "check": 0}
    for name, sm, x0 in _maps():
        barrier = SafetyBarrier(sm, PRM.eps, PRM.beta, PRM.r_v)
        centres = np.asarray(sm.means)[:: max(1, len(sm.means) // 8)]
        for x in [x0, *_states(model, rng, centres, 25)]:
            terms = safety_terms(model, x, barrier, PRM)
            if terms.mode not in SHIELD_MODES:
                continue
            clear = shield_clear(model, x, terms.mode, terms.h_bk, terms.h_cert, barrier, PRM, DT)
            seen["clear" if clear else "check"] += 1
            if not clear:
                continue
            for u in _inputs(model, rng, 40):
                out, braked, checks = shield(model, x, u, terms.h_bk, terms.h_cert, barrier, PRM, DT)
                assert not braked and checks == 0, (name, x, u)  # the skip test itself passed: no evaluation
    assert seen["clear"] > 10 and seen["check"] > 10, seen
    # the layout: full forward at 3 m/s can fire the shield, so the state is "check"
    sm, x0 = two_minima_layout(3.0, PRM)
    barrier = SafetyBarrier(sm, PRM.eps, PRM.beta, PRM.r_v)
    terms = safety_terms(model, x0, barrier, PRM)
    assert not shield_clear(model, x0, terms.mode, terms.h_bk, terms.h_cert, barrier, PRM, DT)


def test_a_model_that_is_not_a_zero_order_hold_of_the_acceleration_is_never_clear():
    class Drifting:  # the double integrator with a drift the bound does not know of
        def __init__(self) -> None:
            self._m = make_model("double_integrator")

        def __getattr__(self, name):
            return getattr(self._m, name)

        def step(self, x, u, dt):
            y = self._m.step(x, u, dt)
            y[0] += 0.01
            return y

    x = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0])
    assert shift_bound(Drifting(), x, PRM, DT) == np.inf
    assert np.isfinite(shift_bound(make_model("double_integrator"), x, PRM, DT))


def _quick_shift_bound_numpy(model, x, params, dt) -> float:
    """quick_shift_bound as numpy writes it (the reference of its float form)."""
    a = min(params.a_max, params.u_max_accel)
    s = float(np.linalg.norm(model.position_velocity(x)))
    a_f, A = model.position_accel(x)
    lo, hi = model.u_bounds(params)
    R = float(np.linalg.norm(a_f)) + float(np.linalg.norm(A, axis=0) @ np.maximum(np.abs(lo), np.abs(hi)))
    return s * dt + 0.5 * R * dt * dt + s * R * dt / a + 1.5 * (R * dt) ** 2 / (2.0 * a)


@pytest.mark.parametrize("model_name", ["double_integrator", "drone"])
def test_the_quick_bound_on_floats_is_numpys_bitwise(model_name):
    model = make_model(model_name)
    rng = np.random.default_rng(31)
    params = [PRM, PRM.updated(u_max_accel=3.7, a_max=1.3), PRM.updated(u_max_accel=0.9, a_max=2.5)]
    for k in range(400):
        x = _states(model, rng, np.zeros((1, 3)), 1)[0]
        if model_name == "drone":
            x[6:] = rng.normal(scale=2.0, size=x.size - 6)  # yaw (and its rate): the input matrix turns
        prm = params[k % len(params)]
        for dt in (DT, 0.005, 0.1):
            assert quick_shift_bound(model, x, prm, dt) == _quick_shift_bound_numpy(model, x, prm, dt), (k, x, dt)
