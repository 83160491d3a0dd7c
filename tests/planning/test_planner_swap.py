"""The planner service's map swap: a version is swapped in at once while a grid build holds the
plan lock, and the grid worker then brings the grid up to date (equal to a rebuild)."""

from __future__ import annotations

import threading
import time

import numpy as np

from services.planner.service import PlannerConfig, PlannerService
from shared.maps.scenes import make_scene
from shared.wire.keys import Keys

START = np.array([-2.6, 0.0, 0.6])


class FakeNode:
    keys = Keys("r0")

    def __init__(self) -> None:
        self.published: list[tuple[str, str, dict]] = []

    def publish(self, key, kind, body, **kw):
        self.published.append((key, kind, body))


def _service(monkeypatch) -> PlannerService:
    monkeypatch.setenv("SPLATPILOT_MAP_DIR", "off")
    svc = PlannerService(PlannerConfig(model="double_integrator"), FakeNode())
    svc.positions["r0"] = START.copy()
    return svc


def test_a_version_swaps_in_while_a_grid_build_holds_the_plan_lock(monkeypatch):
    m = make_scene("pocket").map
    svc = _service(monkeypatch)
    svc.apply_map(1, m)
    with svc._plan_lock:
        assert svc.ensure_grid() and svc.counters["grid_builds"] == 1
    rng = np.random.default_rng(0)
    pv = np.zeros(len(m), np.float32)
    near = np.argsort(np.linalg.norm(m.means - m.means[0], axis=1))[:200]
    pv[near] = rng.uniform(1e-3, 4e-3, len(near)).astype(np.float32)
    v2 = m.with_pos_var(pv)

    held, release = threading.Event(), threading.Event()

    def long_grid_work() -> None:  # stands in for a first grid that takes a minute at 6M splats
        with svc._plan_lock:
            held.set()
            release.wait(30)

    t = threading.Thread(target=long_grid_work)
    t.start()
    held.wait(5)
    t0 = time.perf_counter()
    svc.apply_map(2, v2)
    swap_s = time.perf_counter() - t0
    assert svc.map_version == 2 and svc.planner is not None and svc.planner.grid is None
    assert swap_s < 5.0 and t.is_alive()  # it did not wait for the plan lock
    release.set()
    t.join()
    with svc._plan_lock:
        assert svc.ensure_grid()
    assert svc.counters["grid_updates"] == 1 and svc.counters["grid_builds"] == 1
    updated = svc.planner.grid
    # the same values as a planner that builds the grid of version 2 from scratch
    fresh = _service(monkeypatch)
    fresh.apply_map(2, v2)
    with fresh._plan_lock:
        fresh.ensure_grid()
    assert fresh.counters["grid_builds"] == 1
    np.testing.assert_array_equal(updated.h, fresh.planner.grid.h)
    assert 0 < updated.recomputed < updated.h.size
    # a plan after the swap is made on version 2
    body = svc._plan("g1", START, np.array([2.0, 0.0, 0.6]))
    assert body["map_version"] == 2 and svc.node.published[-1][2]["map_version"] == 2


def test_a_plan_waits_for_the_grid_of_its_version(monkeypatch):
    m = make_scene("pocket").map
    svc = _service(monkeypatch)
    svc.apply_map(1, m)
    body = svc._plan("g1", START, np.array([2.0, 0.0, 0.6]))  # no grid yet: built for the plan
    assert body["map_version"] == 1 and svc.counters["grid_builds"] == 1
    svc.apply_map(2, m.with_pos_var(np.full(len(m), 1e-3, np.float32)))
    body = svc._plan("g2", START, np.array([2.0, 0.0, 0.6]))
    assert body["map_version"] == 2 and svc.counters["grid_updates"] + svc.counters["grid_builds"] == 2


def test_the_version_in_use_again_changes_nothing(monkeypatch):
    """A repeated map.version (it came again while the version was loading: the 6M big-map run
    swapped version 3 in twice, the second after a 17 s grid update) keeps the planner and its grid."""
    m = make_scene("pocket").map
    svc = _service(monkeypatch)
    svc.apply_map(1, m)
    with svc._plan_lock:
        assert svc.ensure_grid()
    planner, grid = svc.planner, svc.planner.grid
    svc.apply_map(1, m.with_pos_var(np.full(len(m), 1e-3, np.float32)))
    assert svc.planner is planner and svc.planner.grid is grid and svc.map_version == 1
    svc.apply_map(2, m.with_pos_var(np.full(len(m), 1e-3, np.float32)))  # a new version does swap
    assert svc.planner is not planner and svc.map_version == 2
