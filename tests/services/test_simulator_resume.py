"""Issue 33, item 3: the simulator checks a state file before resuming it (services/simulator/
resume.py): age (not older than state_max_age_s, not from the future), the run's identity
(model, robot, map), the map's bounds, contact (h_s >= 0), speed; otherwise it starts from the
configured start (or at rest where it was) and says why. In process, then a real simulator
process behind a real router: the red team's impossible file (a year ahead, 3 m/s, before a
stone) is refused and the run has 0 contacts; a good file still resumes."""

from __future__ import annotations

import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from services.simulator.config import SimulatorConfig
from services.simulator.resume import map_id
from services.simulator.simulation import Simulation, StateFile
from shared.maps.scenes import make_scene
from shared.maps.source import MapSource
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode
from tests.helpers_proc import python_module, router, start_process, wait_until

KEYS = Keys("r0")
START = (-0.6, -0.6, 0.6)  # free space in the tiny scene
BEFORE_STONE = (0.3, -0.65, 0.6)  # driving +y from here: contact with the red box 0.6 m on
GOOD = (-0.4, 0.5, 0.6)  # free space, elsewhere than START
YEAR_S = 365 * 86400.0
TINY = MapSource(scene="tiny")


def _record(position, velocity=(0.0, 0.0, 0.0), *, t_wall: float | None = None, **over) -> dict:
    rec = {"model": "double_integrator", "x": [*position, *velocity], "t": 12.5, "seq": 625, "epoch": "0badc0de",
           "collided": False, "t_wall": time.time() if t_wall is None else t_wall, "robot": "r0",
           "map": map_id(TINY)}
    rec.update(over)
    return rec


def _write(path: Path, rec: dict) -> str:
    StateFile(str(path)).write(rec)
    return str(path)


@pytest.fixture(scope="module")
def tiny():
    return make_scene("tiny").map


def _sim(tiny, path: str, **kw) -> Simulation:
    return Simulation(SimulatorConfig(position=START, r_v=0.05, map=TINY, state_file=path, **kw), tiny)


def test_the_impossible_state_file_is_refused_and_the_run_starts_at_the_start(tiny, tmp_path: Path) -> None:
    path = _write(tmp_path / "s", _record(BEFORE_STONE, (0.0, 3.0, 0.0), t_wall=time.time() + YEAR_S))
    sim = _sim(tiny, path)
    assert not sim.resumed and "in the future" in sim.status()["resume_note"]
    np.testing.assert_array_equal(sim.x, [*START, 0, 0, 0])
    assert sim.t == 0.0


@pytest.mark.parametrize("over, why", [
    (dict(t_wall=time.time() - 3600.0), "ago"),
    (dict(t_wall=None), "t_wall"),
    (dict(t_wall="now"), "t_wall"),
    (dict(robot="r7"), "robot"),
    (dict(map="feedbeef"), "map"),
    (dict(x=[0.3, 0.0, 0.6, 0, 0, 0]), "in contact"),  # on the red box's face
    (dict(x=[40.0, 0.0, 0.6, 0, 0, 0]), "outside the map's bounds"),
    (dict(x=[0.0, 0.0, 0.6, 0, 0]), "x"),
    (dict(model="unicycle"), "model"),
])
def test_a_state_file_that_fails_a_check_is_not_resumed_and_says_why(tiny, tmp_path: Path, over, why) -> None:
    rec = _record(GOOD)
    rec.update(over)
    if rec["t_wall"] is None:
        del rec["t_wall"]
    sim = _sim(tiny, _write(tmp_path / "s", rec))
    note = sim.status()["resume_note"]
    assert not sim.resumed and note.startswith("not resumed") and why in note, note
    np.testing.assert_array_equal(sim.x, [*START, 0, 0, 0])


@pytest.mark.parametrize("velocity, why", [((0.0, 3.0, 0.0), "above the limit"),  # 6x v_max
                                           ((0.0, 1.0, 0.0), "cannot brake")])  # 0.25 m to brake, 0.11 m clear
def test_a_state_too_fast_for_the_robot_or_its_clearance_is_resumed_at_rest(tiny, tmp_path: Path,
                                                                             velocity, why) -> None:
    near = (0.3, -0.5, 0.6)
    sim = _sim(tiny, _write(tmp_path / "s", _record(near, velocity)))
    assert sim.resumed and why in sim.status()["resume_note"]
    np.testing.assert_array_equal(sim.x, [*near, 0, 0, 0])
    for _ in range(100):  # 2 s braking (no command): it stays clear
        assert sim.tick() is None
    assert sim.status()["collisions"] == 0


def test_a_good_state_file_resumes_as_written(tiny, tmp_path: Path) -> None:
    sim = _sim(tiny, _write(tmp_path / "s", _record(GOOD, (0.1, 0.0, 0.0), t_wall=time.time() - 3.0)))
    assert sim.resumed and sim.status()["resume_note"] is None
    np.testing.assert_array_equal(sim.x, [*GOOD, 0.1, 0.0, 0.0])
    assert sim.t == 12.5
    old = _record(GOOD)  # written by an older simulator: no robot and map fields
    del old["robot"], old["map"]
    assert _sim(tiny, _write(tmp_path / "old", old)).resumed


def test_its_own_state_file_resumes(tiny, tmp_path: Path) -> None:
    path = str(tmp_path / "s")
    first = _sim(tiny, path)
    first.control({"op": "reset", "position": list(GOOD)})
    first.save_state()
    assert _sim(tiny, path).resumed and _sim(tiny, path).status()["resume_note"] is None


# ----------------------------------------------------------------------------- the process


def _run(endpoint: str, state_file: str, log: Path):
    return start_process(python_module("services.simulator", "--connect", endpoint, "--scene", "tiny",
                                       "--r-v", "0.05", "--position=" + ",".join(map(str, START)), "--rate-hz", "50",
                                       "--state-file", state_file), log)


def test_the_process_refuses_the_impossible_file_and_resumes_a_good_one(tmp_path: Path) -> None:
    bad = _write(tmp_path / "bad.state", _record(BEFORE_STONE, (0.0, 3.0, 0.0), t_wall=time.time() + YEAR_S))
    with router(tmp_path) as endpoint, ServiceNode("tester", KEYS, zenoh_config(connect=[endpoint])) as node:
        states: list[dict] = []
        collisions: list[dict] = []
        lock = threading.Lock()

        def on_state(body: dict) -> None:
            with lock:
                states.append(body)

        node.subscribe(KEYS.sim_state, "sim.state", on_state)
        node.subscribe(KEYS.sim_collision, "sim.collision", collisions.append)
        for path, log in ((bad, "bad.log"), (None, "good.log")):
            if path is None:  # a good file, written just now
                path = _write(tmp_path / "good.state", _record(GOOD, t_wall=time.time()))
            with lock:
                states.clear()
            proc = _run(endpoint, path, tmp_path / log)
            with proc:
                first = wait_until(lambda: (s := list(states)) and s[0], 30,
                                   f"a state:\n{proc.log()}")
                (status,) = node.get(KEYS.sim_status, "sim.status", {"op": "status"}, timeout=5)
                if log == "bad.log":
                    assert first["position"] == list(START) and not status["resumed"]
                    assert "in the future" in status["resume_note"]
                    assert "not resuming from" in proc.log() and "in the future" in proc.log()
                    time.sleep(1.5)  # the red team's contacts came within 1.2 s
                    (status,) = node.get(KEYS.sim_status, "sim.status", {"op": "status"}, timeout=5)
                    assert status["collisions"] == 0 and not collisions
                    assert not status["collided"]
                else:
                    assert first["position"] == list(GOOD) and status["resumed"]
                    assert status["resume_note"] is None and first["t"] >= 12.5
                assert proc.stop(signal.SIGINT) == 0, proc.log()
