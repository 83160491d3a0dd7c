"""Issue 29 in the deployed split loop: the safety service's terms say whether the tick-to-tick shield
can fire ("clear" / "check"), and the controller runs the exact shield on its QP answer on "check"
(services.controller.shielding), braking when it has no barrier of the terms' map version.

The closed loop drives the very functions the two services run per tick, in process: the safety
service's terms_body, its body through the wire codec, and the controller's command (the same call
its tick makes), on real ServiceNodes over a real router. The issue's counterexample: two point
splats, a lateral graze at mid-segment and one just past the stopping point, full-forward nominal,
from h_bk = +1 mm at 1.2-3 m/s, 50 Hz; h_s is judged by brute force at every tick and between ticks
on the exact flow. Without the shield (the split loop before this change) the same loop ends in
contact, which the test checks too."""

import math

import numpy as np
import pytest

from benchmarks.adversarial import MODEL, SUB, dip_bound, episode_start, nominal_fn, two_minima_layout
from services.controller.service import ControllerService
from services.safety.service import SafetyService, _Current
from shared.maps.scenes import make_scene
from shared.params import Params
from shared.safety.backup_shield import backup_value
from shared.safety.barrier import BruteForceBarrier, SafetyBarrier
from shared.safety.cbf import backup_floor
from shared.safety.spatial_index import SpatialIndex
from shared.wire.codec import decode, encode
from tests.services.split_pair import safety_and_controller

PRM = Params()
DT = 1.0 / PRM.control_hz
STEPS = 60  # 1.2 s: past the stop at every start speed here
VERSION = 3


@pytest.fixture(scope="module")
def services(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("split_shield")
    with safety_and_controller(tmp) as pair:
        yield pair


def _use_map(safety: SafetyService, ctl: ControllerService, sm, version: int, ctl_version: int | None) -> None:
    safety.current = _Current(version, SpatialIndex(sm), PRM, 0)
    ctl.shield_map.use(ctl_version or 0, None if ctl_version is None else SpatialIndex(sm))


def _forward(x: np.ndarray, k: int) -> np.ndarray:
    s = float(np.linalg.norm(x[3:]))
    return PRM.u_max_accel * (x[3:] / s if s > 1e-9 else np.array([1.0, 0.0, 0.0]))


def _loop(safety: SafetyService, ctl: ControllerService, sm, x0: np.ndarray, strip_shield: bool = False,
          nominal=_forward, steps: int = STEPS) -> dict:
    """The split loop from x0 (nominal: (x, k) -> u_ref); h_s judged densely by brute force, and
    the sampled h_bk at every tick (shared.safety.backup_shield.backup_value)."""
    judge = BruteForceBarrier(sm, PRM.eps, PRM.beta, PRM.r_v)
    fast = safety.current.barrier
    x = x0.copy()
    lo_tick = lo_between = judge.h(x[:3])
    lo_bk = backup_value(MODEL, x, fast, PRM)
    statuses: dict[str, int] = {}
    shielded = 0
    for k in range(steps):
        terms = safety.terms_body({"stamp": k, "epoch": "e", "x": x})
        assert terms is not None
        terms = decode(encode("safety.terms", terms))  # what crosses the bus
        if strip_shield:  # terms as before the change: no shield field, no mode the shield checks
            for f in ("shield", "h_bk", "h_cert", "safety_mode"):
                terms.pop(f, None)
        u, status, was_shielded, *_ = ctl.command(x, nominal(x, k), terms, PRM, None, None)
        statuses[status] = statuses.get(status, 0) + 1
        shielded += was_shielded
        for j in range(1, SUB + 1):
            hv = judge.h(MODEL.step(x, u, DT * j / SUB)[:3])
            lo_between = min(lo_between, hv)
            if j == SUB:
                lo_tick = min(lo_tick, hv)
        x = MODEL.step(x, u, DT)
        lo_bk = min(lo_bk, backup_value(MODEL, x, fast, PRM))
    return {"lo_tick": lo_tick, "lo_between": lo_between, "statuses": statuses, "shielded": shielded, "lo_bk": lo_bk,
            "speed": float(np.linalg.norm(x[3:]))}


@pytest.mark.parametrize("v0", [1.2, 2.0, 3.0])
def test_the_split_loop_keeps_h_s_positive_on_the_two_minima_layout(services, v0):
    safety, ctl = services
    sm, x0 = two_minima_layout(v0, PRM)
    _use_map(safety, ctl, sm, VERSION, VERSION)
    first = decode(encode("safety.terms", safety.terms_body({"stamp": 0, "epoch": "e", "x": x0})))
    assert first["shield"] == "check" and first["map_version"] == VERSION
    assert 0.0 <= first["h_bk"] < 0.005  # the start: h_bk ~ +1 mm, counted safe
    before = dict(ctl.counters)
    r = _loop(safety, ctl, sm, x0)
    assert r["lo_tick"] >= 0.0 and r["lo_between"] >= 0.0, r  # old split loop: -4.5 cm to -11.7 cm
    assert ctl.counters["shield_brakes"] - before["shield_brakes"] == r["shielded"], r
    assert ctl.counters["shield_checks"] > before["shield_checks"]
    assert "brake_shield_unchecked" not in r["statuses"], r


@pytest.fixture(scope="module")
def bang_bang_episode():
    """The adversarial episode on trained_100k whose sampled h_bk fell below its documented floor
    without the shield (tests/safety/test_backup_shield.py: seed 29, the third start, 2.76 m/s,
    bang-bang nominal): its start, nominal and the floor."""
    sm = make_scene("trained_100k").map
    fast = SafetyBarrier(sm, PRM.eps, PRM.beta, PRM.r_v)
    rng = np.random.default_rng(29)
    means = sm.means.astype(np.float64)
    for _ in range(2):  # the first two starts (their nominals draw nothing before their loops)
        v0 = float(rng.uniform(0.3, 3.0))
        episode_start(fast, means, PRM, v0, rng)
    v0 = float(rng.uniform(0.3, 3.0))
    start = episode_start(fast, means, PRM, v0, rng)
    assert start is not None and 2.7 < v0 < 2.8
    _, lip = backup_floor(fast, DT, PRM)
    return sm, start[0], start[1], np.random.default_rng(rng.integers(1 << 30)), dip_bound(lip, PRM, DT)


@pytest.mark.parametrize("with_shield", [True, False])
def test_the_split_loop_keeps_h_bk_above_its_floor_in_the_bang_bang_episode(services, bang_bang_episode,
                                                                              with_shield):
    safety, ctl = services
    sm, x0, target, rng, floor = bang_bang_episode
    _use_map(safety, ctl, sm, VERSION, VERSION)
    r = _loop(safety, ctl, sm, x0, strip_shield=not with_shield,
              nominal=nominal_fn("bang", target, PRM, np.random.default_rng(2929)))
    assert r["lo_between"] >= 0.0, r
    if with_shield:
        assert r["lo_bk"] >= floor and r["shielded"] > 0, r  # the margin formula's premise holds
    else:  # the deployed split loop before this change: the sampled h_bk fell below it (-3.2 mm < -2.6 mm)
        assert r["lo_bk"] < floor and r["shielded"] == 0, r


@pytest.mark.parametrize("ctl_version", [None, VERSION - 1])
def test_a_check_without_that_map_versions_barrier_brakes(services, ctl_version):
    safety, ctl = services
    sm, x0 = two_minima_layout(3.0, PRM)
    _use_map(safety, ctl, sm, VERSION, ctl_version)  # not loaded yet / the version before
    terms = decode(encode("safety.terms", safety.terms_body({"stamp": 0, "epoch": "e", "x": x0})))
    assert terms["shield"] == "check"
    n = ctl.counters["shield_unchecked"]
    u, status, shielded, *_ = ctl.command(x0, np.array([2.0, 0.0, 0.0]), terms, PRM, None, None)
    assert status == "brake_shield_unchecked" and not shielded
    np.testing.assert_allclose(u, MODEL.brake(x0, PRM))
    assert ctl.counters["shield_unchecked"] == n + 1
    # terms of a params version the controller never heard: it cannot know their box and barrier
    _use_map(safety, ctl, sm, VERSION, VERSION)
    terms_unknown = dict(terms, params_version=7)
    assert ctl.command(x0, np.array([2.0, 0.0, 0.0]), terms_unknown, PRM, None, None)[1] == "brake_shield_unchecked"


def test_a_params_change_in_flight_is_checked_with_the_terms_own_params(services):
    """The controller has moved to params version 1 (another r_v: other barrier settings) while
    the terms still answer version 0: the shield checks with version 0's parameters, as the terms
    were computed, and does not brake for the change (it used to, until both services agreed)."""
    safety, ctl = services
    sm, x0 = two_minima_layout(3.0, PRM)
    _use_map(safety, ctl, sm, VERSION, VERSION)
    terms = decode(encode("safety.terms", safety.terms_body({"stamp": 0, "epoch": "e", "x": x0})))
    assert terms["shield"] == "check" and terms["params_version"] == 0
    old_params, old_version = ctl.params, ctl.params_version
    ctl.on_params({"version": 1, "params": {"r_v": PRM.r_v + 0.05}})
    try:
        assert ctl.params_version == 1 and ctl.params_of(0) is old_params
        n = ctl.counters["shield_checks"]
        u, status, *_ = ctl.command(x0, np.array([2.0, 0.0, 0.0]), terms, ctl.params, None, None)
        assert status != "brake_shield_unchecked" and ctl.counters["shield_checks"] == n + 1
        # the barrier the check used is version 0's: the old r_v
        assert ctl.barrier_of(VERSION, old_params).r_v == PRM.r_v
    finally:
        ctl.params, ctl.params_version = old_params, old_version


@pytest.mark.parametrize("bad", [{"h_bk": "x"}, {"h_cert": None}, {"h_bk": True}, {"map_version": "3"}])
def test_malformed_shield_fields_brake(services, bad):
    safety, ctl = services
    sm, x0 = two_minima_layout(3.0, PRM)
    _use_map(safety, ctl, sm, VERSION, VERSION)
    terms = decode(encode("safety.terms", safety.terms_body({"stamp": 0, "epoch": "e", "x": x0})))
    terms.update(bad)
    assert ctl.command(x0, np.array([2.0, 0.0, 0.0]), terms, PRM, None, None)[1] == "brake_shield_unchecked"


def test_clear_terms_skip_the_shield_and_far_from_everything_no_check_is_made(services):
    safety, ctl = services
    sm, _ = two_minima_layout(1.2, PRM)
    _use_map(safety, ctl, sm, VERSION, None)  # no barrier here at all: "clear" must not need one
    x = np.array([-5.0, 0.0, 0.0, 0.3, 0.0, 0.0])  # slow and 5 m away
    terms = decode(encode("safety.terms", safety.terms_body({"stamp": 0, "epoch": "e", "x": x})))
    assert terms["shield"] == "clear" and math.isfinite(terms["h_cert"])
    n = ctl.counters["shield_checks"]
    u, status, shielded, *_ = ctl.command(x, np.array([2.0, 0.0, 0.0]), terms, PRM, None, None)
    assert status == "ok" and not shielded and ctl.counters["shield_checks"] == n


def test_the_hold_time_is_the_simulators_period(services):
    safety, ctl = services
    sm, x0 = two_minima_layout(3.0, PRM)
    _use_map(safety, ctl, sm, VERSION, VERSION)
    safety.hold.reset()
    holds = [safety.terms_body({"stamp": k, "epoch": "h", "x": x0, "t": 10.0 + k / 200.0})["hold_s"]
             for k in (0, 1, 3)]
    assert holds[0] == DT and abs(holds[1] - 0.005) < 1e-9 and abs(holds[2] - 0.005) < 1e-9  # a skipped state too
    assert safety.terms_body({"stamp": 0, "epoch": "other run", "x": x0, "t": 0.0})["hold_s"] == DT
    # the controller checks the answer for that hold: at 200 Hz full forward moves the stop 4x less
    terms = decode(encode("safety.terms", safety.terms_body({"stamp": 1, "epoch": "other run", "x": x0,
                                                             "t": 0.005})))
    assert abs(terms["hold_s"] - 0.005) < 1e-9 and terms["shield"] == "check"
    for bad in (5.0, -1.0, "0.005", None):  # out of range or not a number: 1 / control_hz
        u, status, *_ = ctl.command(x0, np.array([2.0, 0.0, 0.0]), {**terms, "hold_s": bad}, PRM, None, None)
        assert status == "ok"
