"""The perception service (services.eig) and the controller's use of its directions.

- planned_path: straight-line waypoints to the goal (cut at the horizon) or ahead.
- The controller (in process, a real ServiceNode on a real router) uses fresh directions
  (perception rows turn the robot) and drops them once older than perception_max_age_s,
  keeping the safety row (status ok, h_s >= 0).
- End to end, real processes (map store, safety, simulator, controller, eig; unicycle in the
  tiny scene): the directions reach the controller (perception=True, h_pi set) and turn the
  heading towards the information; malformed inputs do not stop the service.
- With the double integrator the service announces, says why, and publishes nothing.
(The mask's exactness is tested in tests/perception/test_eig.py::test_risk_mask_is_exact.)
"""

import contextlib
import dataclasses
import itertools
import math
import signal
import time
import types

import numpy as np
import pytest

from services.controller.service import ControllerConfig, ControllerService
from services.eig.service import EigConfig, EigService, _Current, planned_path
from shared.maps.scenes import make_scene
from shared.params import Params
from shared.perception.eig import ViewModel
from shared.safety.barrier import SafetyBarrier
from shared.safety.cbf import safety_row
from shared.safety.dynamics import make_model
from shared.safety.spatial_index import SpatialIndex
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode
from tests.helpers_proc import python_module, router, start_process, wait_until

KEYS = Keys("r0")
START = (-0.6, -0.75)  # beside the tiny scene's sphere and blue box, facing +y: the objects lie to the right
YAW0 = math.pi / 2


def wrap(a: float) -> float:
    return math.remainder(a, 2 * math.pi)


def test_planned_path():
    p = np.array([0.0, 0.0, 0.5])
    w = planned_path(p, 0.0, np.array([1.0, 1.0, 2.0]), 5, horizon_m=10.0, lookahead_m=1.0)
    np.testing.assert_allclose(w[0], p)
    np.testing.assert_allclose(w[-1], [1.0, 1.0, 0.5])  # the goal, at the robot's height
    assert w.shape == (5, 3) and np.allclose(np.diff(w, axis=0), w[1] - w[0])
    w = planned_path(p, 0.0, np.array([10.0, 0.0, 0.5]), 4, horizon_m=3.0, lookahead_m=1.0)
    np.testing.assert_allclose(w[-1], [3.0, 0.0, 0.5])  # cut at the horizon
    w = planned_path(p, math.pi / 2, None, 3, horizon_m=3.0, lookahead_m=1.0)
    np.testing.assert_allclose(w[-1], [0.0, 1.0, 0.5], atol=1e-12)  # no goal: ahead along the heading
    with pytest.raises(ValueError, match="backend"):
        EigConfig(backend="gradient")


def test_controller_drops_stale_directions_and_keeps_safety(tmp_path):
    m = make_scene("tiny").map
    P = Params()
    barrier = SafetyBarrier.from_index(SpatialIndex(m), P.eps, P.beta, P.r_v, P.barrier_tol)
    model = make_model("unicycle", height=0.5)
    x = np.array([START[0], START[1], YAW0])
    bv = barrier.evaluate(model.position(x))
    row, psi1 = safety_row(model, x, bv, P)
    assert bv.h > 0
    max_age = 0.3
    telemetry: list[dict] = []
    with contextlib.ExitStack() as st:
        ep = st.enter_context(router(tmp_path))
        cnode = st.enter_context(ServiceNode("controller", KEYS, zenoh_config(connect=[ep])))
        tnode = st.enter_context(ServiceNode("test", KEYS, zenoh_config(connect=[ep])))
        svc = ControllerService(ControllerConfig(connect=[ep], model="unicycle"), cnode)
        svc.on_params({"version": 1, "params": {"perception_max_age_s": max_age}})
        cnode.subscribe(KEYS.sim_state, "sim.state", svc.on_state)
        cnode.subscribe(KEYS.safety_terms, "safety.terms", svc.on_terms)
        cnode.subscribe(KEYS.eig_directions, "eig.directions", svc.on_directions)
        tnode.subscribe(KEYS.ctrl_telemetry, "ctrl.telemetry", telemetry.append)
        stamps = itertools.count()

        def step(directions: bool) -> None:
            """One 50 Hz control period: (directions,) state, its safety terms, one controller tick."""
            k = next(stamps)
            if directions:  # information to the right of the heading: the rows turn the robot clockwise
                tnode.publish(KEYS.eig_directions, "eig.directions",
                              {"stamp": k, "map_version": 1, "d_pi": np.array([1.0, 0.0, 0.0]),
                               "d_eta": np.array([math.cos(0.5), math.sin(0.5), 0.0]), "grad_norm": 2.0})
            tnode.publish(KEYS.sim_state, "sim.state", {"stamp": k, "seq": k, "x": x, "t": 0.02 * k,
                                                        "t_wall": time.time()})
            tnode.publish(KEYS.safety_terms, "safety.terms",
                          {"stamp": k, "map_version": 1, "h": bv.h, "row_A": row.A, "row_b": row.b, "psi1": psi1,
                           "rho_min": bv.rho_min, "compute_ms": 0.1})
            svc.tick(timeout=0.5)
            time.sleep(0.02)  # the control period (the simulated clock), not a wait for a peer

        wait_until(lambda: step(True) or any(t.get("perception") for t in telemetry), 15, "perception in use")
        on = [t for t in telemetry if t.get("perception")]
        assert all(t["status"] == "ok" and t["h_pi"] is not None and t["h_eta"] is not None for t in on)
        assert all(np.asarray(t["u"])[1] < -0.05 for t in on)  # turning towards d_pi (clockwise)

        n0, t_stop = len(telemetry), time.monotonic()
        wait_until(lambda: step(False) or any(t.get("perception") is False for t in telemetry[n0:]), 10,
                   "perception dropped")
        assert time.monotonic() - t_stop >= max_age - 0.05  # kept while fresh, dropped once stale
        for _ in range(10):
            step(False)
        wait_until(lambda: telemetry[-1]["stamp"] == svc._state_seen, 5, "the last telemetry")
        first_off = next(i for i in range(n0, len(telemetry)) if telemetry[i].get("perception") is False)
        after = telemetry[first_off:]
        assert len(after) >= 10 and all(t["perception"] is False and t["h_pi"] is None for t in after)
        assert all(t["status"] == "ok" and t["h_s"] >= 0 for t in after)  # the safety row is still there
        assert all(np.allclose(t["u"], 0.0) for t in after)  # no goal, no perception: the robot holds
        assert all(t["status"] == "ok" and t["h_s"] >= 0 for t in telemetry)
        assert svc.counters["brakes"] == 0


@pytest.fixture
def stack(tmp_path):
    """Router, map store, safety, simulator (unicycle), controller and eig as real processes."""
    with contextlib.ExitStack() as st:
        ep = st.enter_context(router(tmp_path))
        common = ("--connect", ep, "--robot", "r0")

        def start(name, module, *args):
            return st.enter_context(start_process(python_module(module, *common, *args), tmp_path / f"{name}.log"))

        procs = {
            "map_store": start("map_store", "services.map_store", "--scene", "tiny"),
            "safety": start("safety", "services.safety", "--model", "unicycle"),
            "simulator": start("simulator", "services.simulator", "--model", "unicycle", "--scene", "tiny",
                               f"--position={START[0]},{START[1]},0.5", "--heading", str(YAW0)),
            "controller": start("controller", "services.controller", "--model", "unicycle"),
            "eig": start("eig", "services.eig", "--model", "unicycle", "--backend", "fisher"),
        }
        for name, p in procs.items():
            p.wait_for_log(f"{name}: ready", timeout=60)
        yield ep, procs
        for p in procs.values():  # stop them all at once; each Proc then waits for its own
            p.popen.send_signal(signal.SIGINT)
        assert procs["eig"].stop(signal.SIGINT) == 0, procs["eig"].log()
        assert "Traceback" not in procs["eig"].log(), procs["eig"].log()


def test_eig_service_turns_the_heading_towards_information(stack):
    ep, procs = stack
    telemetry, directions, states, collisions = [], [], [], []
    with ServiceNode("test", KEYS, zenoh_config(connect=[ep])) as node:
        node.subscribe(KEYS.ctrl_telemetry, "ctrl.telemetry", telemetry.append)
        node.subscribe(KEYS.eig_directions, "eig.directions", directions.append)
        node.subscribe(KEYS.sim_state, "sim.state", states.append)
        node.subscribe(KEYS.sim_collision, "sim.collision", collisions.append)
        # a payload that is not a message on every topic the service takes: dropped, it goes on
        for key in (KEYS.sim_state, KEYS.ctrl_goal_status, KEYS.map_version, KEYS.params):
            node.session.put(key, b"\x00 not msgpack")

        first = wait_until(lambda: next((t for t in telemetry if t.get("perception")), None), 30,
                           "telemetry with perception")
        assert first["h_pi"] is not None and first["h_eta"] is not None and first["status"] == "ok"
        d0 = directions[0]
        assert d0["backend"] == "fisher" and d0["map_version"] == 1 and d0["n_masked"] > 0
        assert d0["eig"] > 0 and d0["n_prior_views"] >= 1
        for k in ("stamp", "t_wall", "d_pi", "d_eta", "grad_norm", "compute_ms"):
            assert k in d0
        eta0 = np.array([math.cos(YAW0), math.sin(YAW0), 0.0])
        d_pi0 = np.asarray(d0["d_pi"])
        side = math.copysign(1.0, eta0[0] * d_pi0[1] - eta0[1] * d_pi0[0])  # +1: d_pi to the left

        def turned() -> bool:
            return bool(states) and side * wrap(float(states[-1]["x"][2]) - YAW0) >= 0.5

        wait_until(turned, 15, "the heading turning 0.5 rad towards d_pi")
        hp = [t["h_pi"] for t in telemetry if t.get("h_pi") is not None]
        assert max(hp) >= first["h_pi"] + 0.1, (first["h_pi"], max(hp))  # the heading came closer to d_pi
        assert max(d["eig"] for d in directions) >= 2 * d0["eig"]  # the information came into view
        assert not collisions
        assert all(t["h_s"] >= 0 for t in telemetry if t.get("h_s") is not None)
        # the QP solved every tick (a late safety term on this loaded machine brakes, which is also safe)
        assert {t["status"] for t in telemetry} <= {"ok", "brake_no_safety"}, {t["status"] for t in telemetry}
        rate_window = [d["t_wall"] for d in directions]
        assert len(rate_window) >= 3
        assert all(d["stamp"] <= states[-1]["stamp"] for d in directions)
    assert "dropped malformed message" in procs["eig"].log()


def test_malformed_inputs_are_dropped():
    """Bodies that pass the wire check but carry bad fields: counted, logged, never raised."""
    node = types.SimpleNamespace(keys=KEYS)  # the handlers below use no transport
    svc = EigService(EigConfig(model="unicycle"), node)
    svc.on_state({"stamp": 1, "seq": 1, "x": np.zeros(6)})  # a double-integrator state
    svc.on_state({"stamp": 2, "seq": 2, "x": np.array([0.0, np.nan, 0.0])})
    svc.on_state({"stamp": "x", "seq": 2, "x": np.zeros(3)})
    svc.on_goal_status({"id": "g", "status": "active", "position": "nowhere"})
    svc.on_goal_status({"id": "g", "status": "active", "position": [1.0, 2.0]})
    svc.on_params({"version": 3, "params": {"beta1": -1.0}})
    svc.on_params({"version": 4, "params": {"no_such": 1}})
    svc.on_map_version({"version": "one"})
    assert svc.counters["bad_inputs"] == 5 and svc._state is None and svc._goal is None
    assert svc.params == Params() and svc.params_version == 0
    svc.on_state({"stamp": 3, "seq": 3, "x": np.array([1.0, 2.0, 0.5])})
    svc.on_goal_status({"id": "g", "status": "active", "position": [1.0, 2.0, 0.5]})
    svc.on_params({"version": 5, "params": {"beta1": 2.0}})
    assert svc._state["stamp"] == 3 and svc._goal_id == "g" and svc.params.beta1 == 2.0
    svc.on_goal_status({"id": "other", "status": "reached", "position": [0.0, 0.0, 0.0]})
    assert svc._goal_id == "g"  # another goal's end leaves the active one
    svc.on_goal_status({"id": "g", "status": "canceled", "position": [1.0, 2.0, 0.5]})
    assert svc._goal is None
    assert svc.update() is None  # no map yet: nothing to publish, nothing raised


def test_eig_service_idles_for_the_double_integrator(tmp_path):
    with router(tmp_path) as ep, ServiceNode("test", KEYS, zenoh_config(connect=[ep])) as node:
        got = []
        node.subscribe(KEYS.eig_directions, None, got.append)
        with start_process(python_module("services.eig", "--connect", ep, "--model", "double_integrator"),
                           tmp_path / "eig.log") as p:
            out = p.wait_for_log("eig: idle", timeout=60)
            assert "has no heading" in out
            wait_until(lambda: "eig" in node.alive_services(timeout=0.5), 10, "the eig liveliness token")
            node.publish(KEYS.sim_state, "sim.state", {"stamp": 1, "seq": 1, "x": np.zeros(6)})
            assert p.stop(signal.SIGINT) == 0
        assert got == []


class FakeNode:
    """The two transport calls EigService.update makes, scripted (no Zenoh)."""

    def __init__(self, r_min: float | None = 0.3) -> None:
        self.keys = KEYS
        self.r_min = r_min
        self.queries: list[dict] = []
        self.published: list[tuple[str, str, dict]] = []

    def get(self, key, kind, body, timeout=1.0, *, reply_kind=None):
        assert key == KEYS.safety_risk and kind == "safety.risk_query" and reply_kind == "safety.risk"
        self.queries.append(body)
        if self.r_min is None:
            return []
        return [{"ok": True, "r_min": np.full(len(body["points"]), self.r_min), "map_version": 1}]

    def publish(self, key, kind, body, **kw):
        self.published.append((key, kind, body))


def test_update_prior_views_path_and_missing_risk():
    m = make_scene("tiny").map
    node = FakeNode()
    svc = EigService(EigConfig(model="unicycle"), node)
    svc.current = _Current(1, m, svc.config, svc.view, [], 0)
    x = np.array([START[0], START[1], 0.0])  # facing +x: the objects ahead

    def state(stamp, dx=0.0, dyaw=0.0):
        svc.on_state({"stamp": stamp, "seq": stamp, "x": x + [dx, 0.0, dyaw], "t_wall": 1.0})
        return svc.update()

    b1 = state(1)
    assert b1["prior_view_added"] and b1["n_prior_views"] == 1 and b1["stamp"] == 1 and b1["n_masked"] > 0
    assert node.published[-1][:2] == (KEYS.eig_directions, "eig.directions")
    assert np.linalg.norm(b1["d_pi"]) == pytest.approx(1.0) and b1["d_pi"][2] == 0.0
    assert state(1) is None  # the same state is not done twice
    b2 = state(2, dx=0.1)  # moved less than prior_move_m: no new view
    assert not b2["prior_view_added"] and b2["n_prior_views"] == 1
    b3 = state(3, dyaw=0.5)  # turned more than prior_turn_rad
    assert b3["prior_view_added"] and b3["n_prior_views"] == 2
    # the prior lowers the EIG at a pose already taken
    fresh = _Current(1, m, svc.config, svc.view, [], 0)
    pos = svc.model.position(x)
    mask = np.ones(len(m), bool)
    assert svc.current.field.eig(svc.view.camera(pos, 0.0), mask) < 0.5 * fresh.field.eig(svc.view.camera(pos, 0.0),
                                                                                          mask)
    # the path: ahead along the heading without a goal, towards the goal (cut at the horizon) with one
    np.testing.assert_allclose(node.queries[0]["points"][-1], pos + [1.0, 0.0, 0.0])
    svc.on_goal_status({"id": "g", "status": "active", "position": [START[0], START[1] + 10.0, 0.6]})
    state(4)
    np.testing.assert_allclose(node.queries[-1]["points"][-1], pos + [0.0, 3.0, 0.0])
    # no r_min: nothing published
    node.r_min = None
    n = len(node.published)
    assert state(5) is None and len(node.published) == n and svc.counters["skipped_no_risk"] == 1


def test_map_versions_keep_or_rebuild_the_prior():
    m = make_scene("tiny").map
    cfg = EigConfig(model="unicycle")
    view = ViewModel()
    pose = (np.array([START[0], START[1], 0.5]), 0.0)
    c1 = _Current(1, m, cfg, view, [pose], 1)
    assert c1.rebuilt and c1.field.n_views == 1
    fused = dataclasses.replace(m, pos_var=np.full(len(m), 0.01, np.float32))  # what observation fusion changes
    c2 = _Current(2, fused, cfg, view, [pose], 1, previous=c1)
    assert not c2.rebuilt and c2.field is c1.field and c2.version == 2
    moved = dataclasses.replace(m, means=(m.means + np.float32(0.01)).astype(np.float32))
    c3 = _Current(3, moved, cfg, view, [pose, pose], 2, previous=c2)
    assert c3.rebuilt and c3.field is not c1.field and c3.field.n_views == 2 and c3.n_poses == 2
    proxy = EigConfig(model="unicycle", backend="proxy")
    p1 = _Current(1, m, proxy, view, [], 0)
    p2 = _Current(2, fused, proxy, view, [], 0, previous=p1)
    assert p2.field is not p1.field and np.allclose(p2.field.sigma, 0.1)  # sigma = sqrt(pos_var), rebuilt
