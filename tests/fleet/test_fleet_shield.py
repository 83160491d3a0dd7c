"""Issue 29 in the fleet: the site safety service's terms say per robot whether the tick-to-tick shield
can fire (`shield`, `h_bk`, `h_cert`, `hold_s`, as services.safety), and a fleet controller runs the
exact shield on "check" and takes terms without the field as "check" too (never as clear).

The closed loop drives the very functions the two services run per state, in process: the site
safety service's terms_body for robot r0 (r1 parked far off: the pair rows are there), its body
through the wire codec, and the controller's command (the fleet branch: pair rows in the terms), on
real ServiceNodes over a real router; h_s judged by brute force at SUB points between ticks on the
exact flow, 50 Hz. The issue's two-minima layout (a lateral graze at mid-segment, a point just past
the stopping point), full-forward nominal from h_bk = +1 mm at 2 and 3 m/s: checked, h_s >= 0. The
bang-bang episode of tests/services/test_split_shield.py (2.76 m/s on trained_100k): with the shield
the sampled h_bk stays above the margin formula's floor; on the old fleet path (no shield fields,
which the controller took as "clear") it falls to -17 mm, below the floor (-2.6 mm)."""

import contextlib
import time

import numpy as np
import pytest

from benchmarks.adversarial import MODEL, SUB, dip_bound, episode_start, nominal_fn, two_minima_layout
from services.controller.service import ControllerConfig, ControllerService
from services.fleet_safety.service import FleetSafetyConfig, FleetSafetyService
from shared.maps.scenes import make_scene
from shared.params import Params
from shared.safety.backup_shield import backup_value
from shared.safety.barrier import BruteForceBarrier, SafetyBarrier
from shared.safety.cbf import backup_floor
from shared.safety.spatial_index import SpatialIndex
from shared.wire.codec import decode, encode
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode
from tests.helpers_proc import router

PRM = Params()
DT = 1.0 / PRM.control_hz
STEPS = 60  # 1.2 s: past the stop at every start speed here
VERSION = 5
SHIELD_FIELDS = ("shield", "h_bk", "h_cert", "hold_s")


@pytest.fixture(scope="module")
def services(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fleet_shield")
    with contextlib.ExitStack() as st:
        ep = st.enter_context(router(tmp))
        site_node = st.enter_context(ServiceNode("fleet_safety", Keys("site", site="site"), zenoh_config(connect=[ep])))
        ctl_node = st.enter_context(ServiceNode("controller", Keys("r0", site="site"), zenoh_config(connect=[ep])))
        fleet = FleetSafetyService(FleetSafetyConfig(robots=("r0", "r1"), connect=[ep], model="double_integrator"),
                                   site_node)
        ctl = ControllerService(ControllerConfig(connect=[ep], model="double_integrator", site="site"), ctl_node)
        yield fleet, ctl


def _use_map(fleet: FleetSafetyService, ctl: ControllerService, sm, x0: np.ndarray) -> None:
    index = SpatialIndex(sm)
    fleet.barrier = SafetyBarrier.from_index(index, PRM.eps, PRM.beta, PRM.r_v, PRM.barrier_tol)
    fleet.map_version = VERSION
    ctl.shield_map.use(VERSION, SpatialIndex(sm))
    far = x0.copy()
    far[:3] += [0.0, 0.0, 30.0]  # r1 parked far above: heard, too far for a pair row (pair_A is [0, m])
    far[3:] = 0.0
    fleet._latest["r1"] = (far, time.time())
    fleet.holds["r0"].reset()


def _forward(x: np.ndarray, k: int) -> np.ndarray:
    s = float(np.linalg.norm(x[3:]))
    return PRM.u_max_accel * (x[3:] / s if s > 1e-9 else np.array([1.0, 0.0, 0.0]))


def _loop(fleet: FleetSafetyService, ctl: ControllerService, sm, x0: np.ndarray, old_path: bool = False,
          nominal=_forward) -> dict:
    """The fleet loop from x0 (nominal: (x, k) -> u_ref); h_s judged densely by brute force, and the
    sampled h_bk at every tick (shared.safety.backup_shield.backup_value)."""
    judge = BruteForceBarrier(sm, PRM.eps, PRM.beta, PRM.r_v)
    fast = fleet.barrier
    x = x0.copy()
    lo_between = judge.h(x[:3])
    lo_bk = backup_value(MODEL, x, fast, PRM)
    statuses: dict[str, int] = {}
    shielded = 0
    flags: set[str] = set()
    for k in range(STEPS):
        fleet._latest["r1"] = (fleet._latest["r1"][0], time.time())  # r1 heard now: a fresh neighbour
        body = fleet.terms_body("r0", {"stamp": k, "epoch": "e", "x": x, "t": k * DT, "t_wall": time.time()})
        terms = decode(encode("safety.terms", body))  # what crosses the bus
        assert terms["pair_A"] is not None and terms["pair_robots"] == []  # the controller's fleet branch
        flags.add(terms["shield"])
        if old_path:  # the fleet's terms before this change: no shield fields, taken as clear
            for f in SHIELD_FIELDS:
                terms.pop(f)
            terms["shield"] = "clear"
        u, status, was_shielded, *_ = ctl.command(x, nominal(x, k), terms, PRM, None, None)
        statuses[status] = statuses.get(status, 0) + 1
        shielded += was_shielded
        for j in range(1, SUB + 1):
            lo_between = min(lo_between, judge.h(MODEL.step(x, u, DT * j / SUB)[:3]))
        x = MODEL.step(x, u, DT)
        lo_bk = min(lo_bk, backup_value(MODEL, x, fast, PRM))
    return {"lo_between": lo_between, "statuses": statuses, "shielded": shielded, "flags": flags, "lo_bk": lo_bk}


@pytest.mark.parametrize("v0", [2.0, 3.0])
def test_a_fleet_robot_on_the_two_minima_layout_is_checked_and_keeps_h_s_positive(services, v0):
    fleet, ctl = services
    sm, x0 = two_minima_layout(v0, PRM)
    _use_map(fleet, ctl, sm, x0)
    first = decode(encode("safety.terms", fleet.terms_body("r0", {"stamp": 0, "epoch": "s", "x": x0})))
    assert first["shield"] == "check" and first["map_version"] == VERSION and first["hold_s"] == DT
    assert 0.0 <= first["h_bk"] < 0.005  # the start: h_bk ~ +1 mm, counted safe
    before = dict(ctl.counters)
    r = _loop(fleet, ctl, sm, x0)
    assert r["lo_between"] >= 0.0 and "check" in r["flags"], r
    assert "brake_shield_unchecked" not in r["statuses"], r
    assert ctl.counters["shield_checks"] > before["shield_checks"], r
    assert ctl.counters["shield_brakes"] - before["shield_brakes"] == r["shielded"], r


@pytest.mark.parametrize("with_shield", [True, False])
def test_a_fleet_robot_keeps_h_bk_above_its_floor_in_the_bang_bang_episode_only_with_the_shield(
        services, bang_bang_episode, with_shield):
    fleet, ctl = services
    sm, x0, target, floor = bang_bang_episode
    _use_map(fleet, ctl, sm, x0)
    r = _loop(fleet, ctl, sm, x0, old_path=not with_shield,
              nominal=nominal_fn("bang", target, PRM, np.random.default_rng(2929)))
    assert r["lo_between"] >= 0.0 and "brake_shield_unchecked" not in r["statuses"], r
    if with_shield:  # the margin formula's premise holds (measured: min h_bk +4e-6 m, 49 of 60 ticks shielded)
        assert r["lo_bk"] >= floor and r["shielded"] > 0, r
    else:  # the fleet before this change: no shield, h_bk fell to -17 mm, below the floor (-2.6 mm)
        assert r["lo_bk"] < floor and r["shielded"] == 0, r


def test_fleet_terms_without_the_shield_field_are_checked_not_taken_as_clear(services):
    fleet, ctl = services
    sm, x0 = two_minima_layout(3.0, PRM)
    _use_map(fleet, ctl, sm, x0)
    terms = decode(encode("safety.terms", fleet.terms_body("r0", {"stamp": 0, "epoch": "e", "x": x0})))
    n = ctl.counters["shield_unchecked"]
    bare = {k: v for k, v in terms.items() if k not in SHIELD_FIELDS}  # a sender that does not know the field
    u, status, *_ = ctl.command(x0, np.array([2.0, 0.0, 0.0]), bare, PRM, None, None)
    assert status == "brake_shield_unchecked" and ctl.counters["shield_unchecked"] == n + 1
    np.testing.assert_allclose(u, MODEL.brake(x0, PRM))
    # with the fields and no barrier of that map version at the controller: braked, never flown unchecked
    ctl.shield_map.use(VERSION - 1, SpatialIndex(sm))
    assert ctl.command(x0, np.array([2.0, 0.0, 0.0]), terms, PRM, None, None)[1] == "brake_shield_unchecked"


def test_each_robots_hold_is_its_own_simulators_period(services):
    fleet, ctl = services
    sm, x0 = two_minima_layout(3.0, PRM)
    _use_map(fleet, ctl, sm, x0)
    fleet.holds["r1"].reset()
    far = fleet._latest["r1"][0]
    holds = []
    for k in range(3):  # r0 at 200 Hz, r1 at 25 Hz, interleaved: neither's period leaks into the other's
        holds.append(fleet.terms_body("r0", {"stamp": k, "epoch": "a", "x": x0, "t": 1.0 + k / 200.0})["hold_s"])
        holds.append(fleet.terms_body("r1", {"stamp": k, "epoch": "b", "x": far, "t": 7.0 + k / 25.0})["hold_s"])
    assert holds[:2] == [DT, DT]
    np.testing.assert_allclose(holds[2:], [0.005, 0.04, 0.005, 0.04], rtol=1e-9)
    # another run of r0's simulator starts over; a time that is no number is the fallback
    assert fleet.terms_body("r0", {"stamp": 3, "epoch": "new", "x": x0, "t": 0.0})["hold_s"] == DT
    for bad_t in ("0.1", True, float("nan"), None):
        assert fleet.terms_body("r0", {"stamp": 4, "epoch": "new", "x": x0, "t": bad_t})["hold_s"] == DT


@pytest.fixture(scope="module")
def bang_bang_episode():
    """The adversarial episode on trained_100k whose sampled h_bk falls below its documented floor
    without the shield (as tests/services/test_split_shield.py: seed 29, the third start, 2.76 m/s,
    bang-bang nominal): its map, start, target, nominal's generator and the floor."""
    sm = make_scene("trained_100k").map
    fast = SafetyBarrier(sm, PRM.eps, PRM.beta, PRM.r_v)
    rng = np.random.default_rng(29)
    means = sm.means.astype(np.float64)
    for _ in range(2):  # the first two starts (their nominals draw nothing before their loops)
        episode_start(fast, means, PRM, float(rng.uniform(0.3, 3.0)), rng)
    v0 = float(rng.uniform(0.3, 3.0))
    start = episode_start(fast, means, PRM, v0, rng)
    assert start is not None and 2.7 < v0 < 2.8
    _, lip = backup_floor(fast, DT, PRM)
    return sm, start[0], start[1], dip_bound(lip, PRM, DT)
