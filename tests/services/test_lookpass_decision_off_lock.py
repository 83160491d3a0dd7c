"""The looking planner decides a new goal off its plan lock (issue 32): while a decision runs (a
view predictor that takes as long as the test says), a map version swaps in and its grid is
brought up to date (the grid worker's plan lock is free); the decision, made on its snapshot, is
then published with the snapshot's version; a newer goal of the robot that came meanwhile
supersedes it (nothing published for the old one, a clear error to its request)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from services.planner.service import PlannerConfig, PlannerService
from shared.maps.scenes import make_scene
from shared.perception.belief import ViewPredictor
from shared.perception.eig import ViewModel
from shared.wire.keys import Keys
from tests.lookpass_stack import GOAL, SCENE_DENSITY, SIDE_GAP, SIGMA, START, prior

PREDICTOR = ViewPredictor(ViewModel())


class FakeNode:  # (the bus is not what is tested here: tests/services/test_lookpass_services.py has it)
    keys = Keys("r0")

    def __init__(self) -> None:
        self.published: list[tuple[str, str, dict]] = []

    def publish(self, key, kind, body, **kw):
        self.published.append((key, kind, body))


class GatedPredictor:
    """The Fisher predictor, each call waiting for `gate` (the decision's renders, made long)."""

    def __init__(self) -> None:
        self.gate, self.entered = threading.Event(), threading.Event()

    def __call__(self, m, position, yaw, n):
        self.entered.set()
        assert self.gate.wait(30)
        return PREDICTOR(m, position, yaw, n)


@pytest.fixture()
def service(monkeypatch):
    monkeypatch.setenv("SPLATPILOT_MAP_DIR", "off")
    scene = make_scene("side_gap", density=SCENE_DENSITY, y_high=3.2)
    belief = scene.map.with_pos_var(prior(scene.map, SIGMA, SIDE_GAP).astype(np.float32))
    predict = GatedPredictor()
    svc = PlannerService(PlannerConfig(model="double_integrator", lazy_grid=True, look_then_pass=True,
                                       height=scene.fly_height), FakeNode(), predict)
    svc.positions["r0"] = np.array([*START, scene.fly_height])
    svc.apply_map(1, belief)
    with svc._plan_lock:
        assert svc.ensure_grid()
    return svc, predict, belief, scene.fly_height


def _request(svc, goal_id, goal, out):
    try:
        out[goal_id] = svc.on_request({"goal_id": goal_id, "goal": goal})
    except RuntimeError as e:
        out[goal_id] = e


def test_a_map_version_does_not_wait_behind_a_decision(service):
    svc, predict, belief, h = service
    out: dict = {}
    t = threading.Thread(target=_request, args=(svc, "g1", [*GOAL, h], out))
    t.start()
    assert predict.entered.wait(30), "the decision never asked the predictor"
    # the decision is under way: the plan lock is free, a version swaps in and its grid updates
    t0 = time.perf_counter()
    assert svc._plan_lock.acquire(timeout=2.0), "the plan lock is held by the decision"
    try:
        pv = np.asarray(belief.pos_var).copy()
        pv[:50] *= 0.5
        svc.apply_map(2, belief.with_pos_var(pv))
        assert svc.ensure_grid() and svc.map_version == 2
    finally:
        svc._plan_lock.release()
    swap_s = time.perf_counter() - t0
    predict.gate.set()
    t.join(60)
    body = out["g1"]
    assert isinstance(body, dict) and body["plan_kind"] == "look_then_pass", body
    assert body["map_version"] == 1  # decided on its snapshot
    assert [b["goal_id"] for _, kind, b in svc.node.published if kind == "plan.path"] == ["g1"]
    assert svc.active["r0"] is not None and svc.active["r0"].look is not None
    print(f"a version swapped in and its grid updated in {swap_s:.2f} s while the decision ran")


def test_a_newer_goal_supersedes_a_decision_under_way(service):
    svc, predict, _, h = service
    out: dict = {}
    first = threading.Thread(target=_request, args=(svc, "g1", [*GOAL, h], out))
    first.start()
    assert predict.entered.wait(30)
    second = threading.Thread(target=_request, args=(svc, "g2", [2.0, -1.0, h], out))
    second.start()
    time.sleep(0.5)  # (g2's decision starts: its ticket is the newer one)
    predict.gate.set()
    first.join(60)
    second.join(60)
    assert isinstance(out["g1"], RuntimeError) and "superseded" in str(out["g1"]), out["g1"]
    assert isinstance(out["g2"], dict), out["g2"]
    assert [b["goal_id"] for _, kind, b in svc.node.published if kind == "plan.path"] == ["g2"]
    assert svc.counters["decisions_superseded"] == 1 and svc.active["r0"].goal_id == "g2"
