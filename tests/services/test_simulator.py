"""services.simulator: the model in process (unicycle, braking, contact), and the real
process behind a real router: states, commands, braking, pause/resume/reset, collisions."""

from __future__ import annotations

import logging
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from services.simulator.config import SimulatorConfig
from services.simulator.service import log_outages
from services.simulator.simulation import STALE_RUN_LOGGED, Simulation
from shared.maps.scenes import make_scene
from shared.safety.dynamics import DoubleIntegrator3D
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode
from tests.helpers_proc import python_module, router, start_process, wait_until

KEYS = Keys("r0")
DT = 0.02
START = (-0.6, -0.6, 0.6)  # free space in the tiny scene (clearance ~0.43 m for r = 0.05 m)
NEAR_BOX = (0.3, -0.7, 0.6)  # driving +y from here hits the red box at y ~ 0


# ----------------------------------------------------------------------------- in process


def test_unicycle_follows_commands_and_stops_when_stale() -> None:
    cfg = SimulatorConfig(model="unicycle", height=0.4, position=(0.0, 0.0, 0.0), heading=0.5, rate_hz=50,
                          command_max_age_s=0.1)
    sim = Simulation(cfg, None)
    assert sim.state_body()["position"] == [0.0, 0.0, 0.4]
    assert sim.set_command({"stamp": 0, "u": [1.0, 0.0], "status": "ok"}, now=0.0)
    sim.tick(now=0.05)
    x = sim.state_body()["x"]
    v = 0.5  # u = 1 m/s is clipped to the box (v_max 0.5 m/s), as an actuator would
    np.testing.assert_allclose(x, [v * DT * np.cos(0.5), v * DT * np.sin(0.5), 0.5], atol=1e-12)
    assert sim.status()["clipped_commands"] == 1
    assert sim.state_body()["cmd_stamp"] == 0 and not sim.state_body()["braking"]
    sim.tick(now=0.2)  # the command is 0.2 s old > 0.1 s: stop
    np.testing.assert_array_equal(sim.state_body()["x"], x)
    assert sim.state_body()["braking"] and sim.status()["stale_ticks"] == 1
    assert not sim.set_command({"stamp": 1, "u": [1.0, 0.0, 0.0]}) and not sim.set_command({"stamp": 1, "u": "go"})
    assert not sim.set_command({"stamp": 1, "u": [float("nan"), 0.0]}) and sim.status()["bad_commands"] == 3


def test_outages_are_counted_on_the_tick_and_written_by_the_logger(caplog) -> None:
    """An outage (>= STALE_RUN_LOGGED stale ticks ended by a fresh command) is queued by the tick;
    the logger thread writes one line for all outages of its period, and a short gap is no outage."""
    cfg = SimulatorConfig(model="unicycle", height=0.4, position=(0.0, 0.0, 0.0), rate_hz=50, command_max_age_s=0.1)
    sim = Simulation(cfg, None)
    t = 0.0
    for stamp, stale in ((0, 5), (1, STALE_RUN_LOGGED - 1), (2, 7), (3, 0)):
        for _ in range(stale):
            t += 0.2
            sim.tick(now=t)  # no fresh command: braking
        assert sim.set_command({"stamp": stamp, "u": [0.1, 0.0], "status": "ok"}, now=t)
        sim.tick(now=t)
    assert [n for n, _, _ in sim.outages] == [5, 7]  # the run of 2 is shorter than an outage
    stop = threading.Event()
    with caplog.at_level(logging.WARNING, logger="splatpilot.simulator"):
        logger = threading.Thread(target=log_outages, args=(sim, stop, 0.01))
        logger.start()
        wait_until(lambda: not sim.outages and any("outage" in r.message for r in caplog.records), 5.0)
        stop.set()
        logger.join(5.0)
    lines = [r.message for r in caplog.records if "outage" in r.message]
    assert len(lines) == 1 and "2 outage(s)" in lines[0] and "the longest: 7 ticks" in lines[0]
    assert "the command for state 2" in lines[0]


@pytest.mark.parametrize("v0", [(0.5, -0.3, 0.1), (0.6, 0.0, 0.0), (0.04, 0.0, 0.0), (1e-12, 0.0, 0.0)])
def test_double_integrator_brakes_to_exact_rest(v0) -> None:
    """No command: decelerate at a_max (model.brake), never reverse, end exactly at rest."""
    a_max = 2.0
    sim = Simulation(SimulatorConfig(x0=(0, 0, 1, *v0), a_max=a_max, u_max_accel=2.0, rate_hz=50), None)
    v_prev = np.array(v0, dtype=np.float64)
    for k in range(100):  # 2 s
        sim.tick()
        v = sim.state_body()["x"][3:]
        assert np.dot(v, v0) >= 0  # no reversal
        decel = np.linalg.norm(v_prev) - np.linalg.norm(v)
        assert -1e-12 <= decel <= a_max * DT + 1e-12
        if k == 0 and np.linalg.norm(v0) > 0.5:  # far from rest: full a_max
            assert decel == pytest.approx(a_max * DT, abs=1e-12)
        v_prev = v
        if not np.any(v):
            break
    assert np.all(v == 0.0) and sim.status()["stale_ticks"] == k + 1


def test_contact_is_reported_once_per_entry() -> None:
    tiny = make_scene("tiny").map
    sim = Simulation(SimulatorConfig(position=NEAR_BOX, r_v=0.05), tiny)
    hits = []
    for k in range(200):
        sim.set_command({"stamp": k, "u": [0.0, 2.0, 0.0]})
        hit = sim.tick()
        if hit is not None:
            hits.append(hit)
        if sim.state_body()["position"][1] > 0.05:
            break
    assert len(hits) == 1 and hits[0]["clearance"] < 0 and -0.2 < hits[0]["position"][1] < 0.1
    assert sim.status()["collided"] and sim.status()["collisions"] == 1
    assert sim.control({"op": "reset"})["collided"] is False


def test_skipped_contact_checks_are_a_certified_lower_bound() -> None:
    """Between exact checks the published clearance never exceeds the exact one, and the
    first tick in contact is the same as with an exact check every tick."""
    tiny = make_scene("tiny").map
    fast = Simulation(SimulatorConfig(position=(-1.2, -0.3, 0.6), r_v=0.1), tiny)
    contact = fast.contact
    first_contact_exact = first_contact_fast = None
    skipped = 0
    for k in range(400):
        fast.set_command({"stamp": k, "u": [1.0, 0.3, 0.0]})
        hit = fast.tick()
        p = np.asarray(fast.state_body()["position"])
        exact, _ = contact.clearance(p)
        assert fast.clearance <= exact + 1e-12
        skipped += fast.clearance != exact
        if exact < 0 and first_contact_exact is None:
            first_contact_exact = k
        if hit is not None and first_contact_fast is None:
            first_contact_fast = k
        if first_contact_exact is not None:
            break
    assert first_contact_exact is not None and first_contact_fast == first_contact_exact
    assert skipped > 0  # the skip did happen


def _drive_through_boxes(sim: Simulation, ticks: int) -> list[np.ndarray]:
    """Back and forth into the tiny scene's red box (in and out of contact 12 times); the positions."""
    out = []
    for k in range(ticks):
        sim.set_command({"stamp": k, "u": [0.0, 2.0 * np.cos(0.03 * k), 0.0]})
        sim.tick()
        out.append(np.asarray(sim.state_body()["position"]))
    return out


def test_the_contact_checker_reports_every_contact_of_the_inline_check() -> None:
    """Off the tick, the checker reports the same contacts (stamp, splat, clearance) as the
    inline exact check, and checks every position the bound could not clear; a slow check
    makes ticks wait (never skip) once CONTACT_LAG_MAX positions are pending."""
    from services.simulator import contact as simcontact

    tiny = make_scene("tiny").map
    cfg = SimulatorConfig(position=NEAR_BOX, r_v=0.05, rate_hz=50)
    inline = Simulation(cfg, tiny)
    inline_hits = []
    for k in range(600):
        inline.set_command({"stamp": k, "u": [0.0, 2.0 * np.cos(0.03 * k), 0.0]})
        if (hit := inline.tick()) is not None:
            inline_hits.append(hit)
    assert len(inline_hits) >= 2  # the path enters contact more than once

    for slow_s in (0.0, 0.002):
        sim = Simulation(cfg, tiny)
        exact = sim.contact.clearance
        checked: list[np.ndarray] = [sim._exact[0]]  # the start's exact check, made inline

        def slow(p: np.ndarray, exact=exact, checked=checked, slow_s=slow_s) -> tuple[float, int]:
            checked.append(np.asarray(p).copy())
            threading.Event().wait(slow_s)
            return exact(p)

        sim.contact.clearance = slow  # type: ignore[method-assign]
        hits: list[dict] = []
        stop = threading.Event()
        sim.start_contact_checker(hits.append, stop)
        positions = _drive_through_boxes(sim, 600)
        assert sim.drain_contact_checks(10.0)
        stop.set()
        assert [(h["stamp"], h["splat"]) for h in hits] == [(h["stamp"], h["splat"]) for h in inline_hits]
        assert np.allclose([h["clearance"] for h in hits], [h["clearance"] for h in inline_hits], atol=1e-12)
        assert sim.status()["collisions"] == len(inline_hits)
        Q = np.asarray(checked, dtype=np.float64)
        reach = 0.5 * np.array([exact(q)[0] for q in checked])  # each exact check once
        for p in positions:  # every position is cleared by an exact check or by the certified bound
            d = np.linalg.norm(Q - p, axis=1)
            assert bool(np.any((Q == p).all(axis=1) | (d < reach))), p
        if slow_s:
            assert sim.status()["contact_lag_max"] <= simcontact.CONTACT_LAG_MAX


def test_config_is_checked() -> None:
    for bad in (dict(model="tank"), dict(rate_hz=0), dict(r_v=-1), dict(command_max_age_s=0),
                dict(position=(0, 0)), dict(a_max=0.0)):
        with pytest.raises(ValueError):
            SimulatorConfig(**bad)


# ----------------------------------------------------------------------------- the process


class Controller:
    """A test controller: records states and (if `u` is set) answers each with a ctrl.cmd."""

    def __init__(self, node: ServiceNode) -> None:
        self.node = node
        self.lock = threading.Lock()
        self.states: list[dict] = []
        self.collisions: list[dict] = []
        self.u: list[float] | None = None
        node.subscribe(KEYS.sim_state, "sim.state", self._on_state)
        node.subscribe(KEYS.sim_collision, "sim.collision", self._on_collision)

    def _on_state(self, body: dict) -> None:
        with self.lock:
            self.states.append(body)
            u = self.u
        if u is not None:
            self.node.publish(KEYS.ctrl_cmd, "ctrl.cmd", {"stamp": body["seq"], "u": np.asarray(u), "status": "ok"})

    def _on_collision(self, body: dict) -> None:
        with self.lock:
            self.collisions.append(body)

    def since(self, seq: int) -> list[dict]:
        with self.lock:
            return [s for s in self.states if s["seq"] > seq]

    def last(self) -> dict | None:
        with self.lock:
            return self.states[-1] if self.states else None

    def control(self, body: dict) -> dict:
        (r,) = self.node.get(KEYS.sim_control, "sim.control", body, timeout=5)
        assert r["ok"] is True, r
        return r

    def reset(self, position) -> int:
        """Reset to rest at `position`; return the seq after which states are of the new run."""
        with self.lock:
            self.u = None
        r = self.control({"op": "reset", "position": list(position)})
        return r["seq"]


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    d = tmp_path_factory.mktemp("sim")
    with router(d) as endpoint:
        proc = start_process(
            python_module(
                "services.simulator",
                "--connect",
                endpoint,
                "--scene",
                "tiny",
                "--r-v",
                "0.05",
                "--position=" + ",".join(map(str, START)),
                "--rate-hz",
                "50",
                "--command-max-age",
                "0.2",
                "--a-max",
                "2.0",
            ),
            d / "simulator.log",
        )
        with proc, ServiceNode("tester", KEYS, zenoh_config(connect=[endpoint])) as node:
            def up() -> bool:
                if proc.popen.poll() is not None:
                    raise AssertionError(f"simulator exited rc={proc.popen.returncode}:\n{proc.log()}")
                return "simulator" in node.alive_services(timeout=0.5)

            wait_until(up, 30, "simulator liveliness")
            yield Controller(node), proc
            assert proc.popen.poll() is None, proc.log()
            assert proc.stop(signal.SIGINT) == 0, proc.log()


def test_states_arrive_in_order(sim) -> None:
    ctl, _ = sim
    seq0 = ctl.reset(START)
    got = wait_until(lambda: (s := ctl.since(seq0)) and len(s) >= 10 and s, 5, "10 states")
    seqs = [s["seq"] for s in got]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    s = got[-1]
    assert s["stamp"] == s["seq"] and s["model"] == "double_integrator" and s["heading"] is None
    assert s["x"].dtype == np.float64 and s["x"].shape == (6,) and s["position"] == s["x"][:3].tolist()
    assert s["paused"] is False and s["collided"] is False and isinstance(s["t_wall"], float)
    consecutive = [(a, b) for a, b in zip(got, got[1:]) if b["seq"] == a["seq"] + 1]
    assert consecutive and all(abs(b["t"] - a["t"] - DT) < 1e-9 for a, b in consecutive)


def test_the_monitor_stream_copies_states_at_about_monitor_hz(sim) -> None:
    """sim/state_slow (the gateway's and planner's stream) carries the very messages of sim/state,
    one per 1/20 s slot: at 50 Hz, about 20 a second, not every state."""
    ctl, _ = sim
    slow: list[dict] = []
    lock = threading.Lock()

    def on_slow(body: dict) -> None:
        with lock:
            slow.append(body)

    sub = ctl.node.subscribe(KEYS.sim_state_slow, "sim.state", on_slow)
    try:
        wait_until(lambda: len(slow) >= 2, 5, "the monitor stream")
        with lock:
            slow.clear()
        time.sleep(3.0)
        with lock:
            got = list(slow)
    finally:
        sub.undeclare()
    assert 45 <= len(got) <= 75, len(got)  # 20 Hz for 3 s; the full stream would be 150
    by_seq = {s["seq"]: s for s in ctl.since(got[0]["seq"] - 1)}
    for s in got:
        full = by_seq.get(s["seq"])
        assert full is not None and np.array_equal(full["x"], s["x"]) and full["t"] == s["t"], s["seq"]
    gaps = np.diff([s["seq"] for s in got])
    assert gaps.min() >= 2 and gaps.max() <= 6, gaps  # every 2-3 ticks, bounded


def test_commands_accelerate_then_it_brakes_to_rest(sim) -> None:
    ctl, _ = sim
    seq0 = ctl.reset(START)
    with ctl.lock:
        ctl.u = [1.0, 0.0, 0.0]
    moved = wait_until(lambda: (s := ctl.last()) and s["seq"] > seq0 and s["position"][0] > START[0] + 0.05 and s,
                       5, "the robot moving +x")
    assert moved["x"][3] > 0.2 and moved["x"][4] == 0.0 and moved["x"][5] == 0.0
    assert moved["position"][1:] == list(START[1:])
    # each commanded step is the model's step with the applied input
    run = ctl.since(seq0)
    model = DoubleIntegrator3D()
    pairs = [(a, b) for a, b in zip(run, run[1:]) if b["seq"] == a["seq"] + 1 and not b["braking"]]
    assert len(pairs) >= 5
    for a, b in pairs:
        np.testing.assert_array_equal(b["u"], [1.0, 0.0, 0.0])
        np.testing.assert_allclose(b["x"], model.step(a["x"], b["u"], DT), atol=1e-12)
        assert b["cmd_stamp"] is not None and b["cmd_stamp"] < b["seq"]
    # stop commanding: after command_max_age_s it brakes at a_max to exactly zero velocity
    with ctl.lock:
        ctl.u = None
    stopped_at = ctl.last()["seq"]
    rest = wait_until(lambda: (s := ctl.last()) and s["seq"] > stopped_at and not np.any(s["x"][3:]) and s,
                      5, "the robot at rest")
    assert rest["braking"] is True
    after = wait_until(lambda: (s := ctl.since(rest["seq"])) and len(s) >= 3 and s, 5, "states at rest")
    assert all(s["position"] == rest["position"] for s in after)
    braking = [s for s in ctl.since(stopped_at) if s["braking"] and s["seq"] <= rest["seq"]]
    decel = [np.linalg.norm(a["x"][3:]) - np.linalg.norm(b["x"][3:]) for a, b in zip(braking, braking[1:])
             if b["seq"] == a["seq"] + 1]
    assert decel and max(decel) == pytest.approx(2.0 * DT, abs=1e-9) and min(decel) >= 0  # a_max = 2 m/s^2


def test_pause_resume_reset(sim) -> None:
    ctl, _ = sim
    seq0 = ctl.reset(START)
    with ctl.lock:
        ctl.u = [0.0, 0.5, 0.0]
    wait_until(lambda: (s := ctl.last()) and s["seq"] > seq0 + 5, 5, "a few commanded states")
    r = ctl.control({"op": "pause"})
    assert r["paused"] is True
    frozen = wait_until(lambda: (s := ctl.since(r["seq"])) and len(s) >= 5 and s, 5, "paused states")
    assert all(s["paused"] for s in frozen)
    assert all(s["t"] == frozen[0]["t"] and np.array_equal(s["x"], frozen[0]["x"]) for s in frozen)
    r = ctl.control({"op": "resume"})
    assert r["paused"] is False
    going = wait_until(lambda: (s := ctl.since(r["seq"])) and s[-1]["t"] > frozen[0]["t"] + 0.05 and s, 5, "resumed")
    assert going[-1]["position"][1] > frozen[0]["position"][1]
    x_new = np.array([0.1, -0.7, 0.5, 0.0, 0.0, 0.0])
    with ctl.lock:
        ctl.u = None
    r = ctl.control({"op": "reset", "x": x_new})
    np.testing.assert_array_equal(r["x"], x_new)
    assert r["t"] == 0.0 and r["collided"] is False
    nxt = wait_until(lambda: (s := ctl.since(r["seq"])) and s, 5, "a state after reset")
    np.testing.assert_array_equal(nxt[0]["x"], x_new)
    for bad in ({"op": "reset", "x": [1.0, 2.0]}, {"op": "reset", "x": [float("nan")] * 6}, {"op": "jump"}):
        (e,) = ctl.node.get(KEYS.sim_control, "sim.control", bad, timeout=5)
        assert e["ok"] is False and e["error"]


def test_driving_into_an_obstacle_is_a_collision(sim) -> None:
    ctl, _ = sim
    seq0 = ctl.reset(NEAR_BOX)
    with ctl.lock:
        n_before = len(ctl.collisions)
        ctl.u = [0.0, 2.0, 0.0]
    wait_until(lambda: len(ctl.collisions) > n_before, 5, "a sim.collision message")
    with ctl.lock:
        ctl.u = None
        hit = ctl.collisions[n_before]
    assert hit["stamp"] > seq0 and hit["clearance"] < 0 and isinstance(hit["splat"], int)
    assert -0.2 < hit["position"][1] < 0.1 and hit["position"][0] == NEAR_BOX[0]
    state = wait_until(lambda: next((s for s in ctl.since(seq0) if s["seq"] == hit["stamp"]), None), 5,
                       "the state of the collision")
    assert state["position"] == hit["position"]
    # the exact check runs off the tick (contact checker): `collided` is set in a state at most
    # CONTACT_LAG_MAX ticks after the one where the contact happened, and stays set
    from services.simulator.contact import CONTACT_LAG_MAX

    flagged = wait_until(lambda: next((s for s in ctl.since(hit["stamp"]) if s["collided"]), None), 5,
                         "a state with collided set")
    assert hit["stamp"] <= flagged["seq"] <= hit["stamp"] + CONTACT_LAG_MAX
    status = ctl.control({"op": "status"})
    assert status["collided"] is True and status["collisions"] >= 1
    assert ctl.reset(START) and ctl.control({"op": "status"})["collided"] is False


def test_bad_commands_are_dropped_and_counted(sim) -> None:
    ctl, proc = sim
    before = ctl.control({"op": "status"})
    ctl.node.publish(KEYS.ctrl_cmd, "ctrl.cmd", {"stamp": 0, "u": [1.0, 2.0], "status": "ok"})
    ctl.node.publish(KEYS.ctrl_cmd, "ctrl.cmd", {"stamp": 0, "u": "fast", "status": "ok"})
    ctl.node.session.put(KEYS.ctrl_cmd, b"\x00not msgpack")
    wait_until(lambda: ctl.control({"op": "status"})["bad_commands"] >= before["bad_commands"] + 2, 5,
               "bad commands counted")
    s = wait_until(lambda: (st := ctl.control({"op": "status"}))["ticks"] > before["ticks"] and st, 5, "a tick")
    assert isinstance(s["missed_ticks"], int) and s["rate_hz"] == 50 and s["commands"] >= 0
    assert proc.popen.poll() is None


def test_no_realtime_max_ticks_unicycle_process(tmp_path: Path) -> None:
    """A second configuration end to end: unicycle, as fast as possible, exits by itself (rc 0)."""
    with router(tmp_path) as endpoint, ServiceNode("t2", KEYS, zenoh_config(connect=[endpoint])) as node:
        states: list[dict] = []
        node.subscribe(KEYS.sim_state, "sim.state", states.append)
        proc = start_process(python_module("services.simulator", "--connect", endpoint, "--model", "unicycle",
                                           "--height", "0.3", "--position", "0,0,0", "--heading", "1.0",
                                           "--no-realtime", "--max-ticks", "2000"), tmp_path / "uni.log")
        with proc:
            assert proc.popen.wait(30) == 0, proc.log()
        assert "no ground-truth map" in proc.log()
    if states:  # it may finish before our subscription reaches it; when seen, they are unicycle states
        assert states[-1]["model"] == "unicycle" and states[-1]["heading"] is not None
        assert states[-1]["position"][2] == 0.3


def test_commands_are_clipped_to_the_box_and_old_or_forged_stamps_ignored() -> None:
    """Issue 13: u = -50 does not give 10 m/s; a command for an older state than the last
    applied one, or with a string stamp, or for a state not yet published, is ignored."""
    cfg = SimulatorConfig(x0=(0, 0, 1, 0, 0, 0), u_max_accel=2.0, rate_hz=50)
    sim = Simulation(cfg, None)
    for _ in range(3):
        sim.tick()
    assert sim.set_command({"stamp": 3, "u": [-50.0, 0.0, 0.0]}, now=0.0)
    for _ in range(5):
        sim.tick(now=0.0)
    v = sim.state_body()["x"][3:]
    assert v[0] == pytest.approx(-2.0 * 5 * DT) and sim.status()["clipped_commands"] == 1
    assert not sim.set_command({"stamp": 2, "u": [1.0, 0.0, 0.0]})  # older state than the last applied
    assert sim.status()["old_commands"] == 1
    assert not sim.set_command({"stamp": "8", "u": [1.0, 0.0, 0.0]})
    assert not sim.set_command({"stamp": 10_000, "u": [1.0, 0.0, 0.0]})  # a state not yet published
    assert not sim.set_command({"stamp": True, "u": [1.0, 0.0, 0.0]})
    assert sim.status()["bad_commands"] == 3
    assert sim.set_command({"stamp": 8, "u": [0.5, 0.0, 0.0]})
    assert sim.status()["commands"] == 2


def test_command_latency_histogram_counts_the_first_answer_of_each_state() -> None:
    """Latency = receipt of the first command answering a state - that state's t_wall; a second
    answer, an unknown stamp and a stamp older than the ring are not counted; percentiles come
    out of the histogram to its bin width."""
    from services.simulator.timing import CommandLatency

    lat = CommandLatency()
    rng = np.random.default_rng(0)
    truth = rng.uniform(0.2, 4.0, 500)  # ms
    for k, ms in enumerate(truth):
        lat.published(k, 1000.0 + k)
        lat.answered(k, 1000.0 + k + ms * 1e-3)
        lat.answered(k, 1000.0 + k + 1.0)  # a second command for the same state: ignored
    lat.answered(10_000, 0.0)  # never published
    lat.published(2000, 5.0)
    lat.published(2000 + CommandLatency.RING, 6.0)  # overwrites stamp 2000's slot
    lat.answered(2000, 5.001)
    assert lat.n == 500 and lat.counts.sum() == 500
    centres = CommandLatency.EDGES_MS[:-1]
    cdf = np.cumsum(lat.counts) / lat.n
    p50 = centres[np.searchsorted(cdf, 0.5)]
    assert abs(p50 - np.percentile(truth, 50)) <= 0.011
    lat.published(3000, 0.0)
    lat.answered(3000, 2000.0)  # 2e6 ms: the overflow bin
    assert lat.counts[-1] == 1


def test_command_hop_histogram_takes_only_a_finite_number_t_wall() -> None:
    """The command's own hop (its t_wall -> receipt) is counted beside the loop's latency, for
    the first answer only; a t_wall that is missing, not a number, a bool or not finite is a
    stranger's field and is skipped (the latency itself is still counted)."""
    from services.simulator.timing import CommandLatency

    lat = CommandLatency()
    for k, t_sent in enumerate([1000.0003, None, "1000", True, float("nan"), float("inf"), 1000]):
        lat.published(k, 999.999)
        lat.answered(k, 1000.0005, t_sent)
        lat.answered(k, 1000.0009, 1000.0)  # a second command for the state: neither counted
    assert lat.n == 7 and lat.counts.sum() == 7
    assert lat.hop_counts.sum() == 2  # 1000.0003 (0.2 ms) and the int 1000 (0.5 ms)
    centres = CommandLatency.EDGES_MS[:-1]
    assert np.allclose(np.sort(centres[np.nonzero(lat.hop_counts)[0]]), [0.2, 0.5], atol=0.011)  # to the bin


def test_latency_op_of_the_control_queryable() -> None:
    sim = Simulation(SimulatorConfig(model="double_integrator", rate_hz=100.0), None)
    body = sim.state_body()
    assert sim.set_command({"stamp": body["stamp"], "u": [0.0, 0.0, 0.0], "status": "ok"})
    got = sim.control({"op": "latency"})
    assert got["ok"] and got["n"] == 1 and int(got["counts"].sum()) == 1
    assert len(got["edges_ms"]) == len(got["counts"]) + 1
    assert int(got["hop_counts"].sum()) == 0  # the command had no t_wall


def test_sim_status_is_read_only_over_the_wire(sim) -> None:
    """sim/status answers status and latency; a reset or pause sent there is refused by the
    validator (the ACL lets operators ask sim/status, never sim/control)."""
    node = sim[0].node
    got = node.get(KEYS.sim_status, "sim.status", {"op": "status"}, timeout=5.0)
    assert got[0]["ok"] and got[0]["ticks"] >= 0
    lat = node.get(KEYS.sim_status, "sim.status", {"op": "latency"}, timeout=5.0)
    assert lat[0]["ok"] and len(lat[0]["edges_ms"]) == len(lat[0]["counts"]) + 1
    for op in ("reset", "pause"):
        bad = node.get(KEYS.sim_status, "sim.status", {"op": op}, timeout=5.0)
        assert bad and not bad[0].get("ok") and "op" in bad[0]["error"], bad
    assert not node.get(KEYS.sim_status, "sim.status", {"op": "status"}, timeout=5.0)[0]["paused"]


def test_state_file_keeps_the_newest_intact_record(tmp_path: Path) -> None:
    """Two checksummed slots: the newest intact write wins across reopenings (a restarted
    simulator's seq starts at 0 again); a torn slot falls back to the previous write; no
    file or nothing intact is None, and a run resumes from what the last one saved."""
    from services.simulator.simulation import StateFile

    path = str(tmp_path / "sim.state")
    assert StateFile.read(path) is None
    f = StateFile(path)
    for k in range(5):
        f.write({"seq": k})
    assert StateFile.read(path) == {"seq": 4}
    g = StateFile(path)  # a restart: its writes go on after the file's newest
    g.write({"seq": 0, "restarted": True})
    assert StateFile.read(path) == {"seq": 0, "restarted": True}
    with open(path, "r+b") as raw:  # tear the newest slot (a crash mid-write)
        raw.seek((g.n % 2) * StateFile.SLOT + 30)
        raw.write(b"\xff\xff")
    assert StateFile.read(path) == {"seq": 4}
    with open(path, "r+b") as raw:
        raw.write(b"\0" * (2 * StateFile.SLOT))
    assert StateFile.read(path) is None
    with pytest.raises(ValueError, match="does not fit"):
        g.write({"x": "y" * 2000})

    cfg = SimulatorConfig(model="double_integrator", position=(1.0, 2.0, 0.5), state_file=path)
    sim = Simulation(cfg, None)
    sim.x[:3] = [3.0, -1.0, 0.7]
    sim.save_state()
    again = Simulation(cfg, None)
    assert again.resumed
    np.testing.assert_array_equal(again.x[:3], [3.0, -1.0, 0.7])


def test_a_command_is_held_at_most_a_few_periods_then_the_robot_brakes() -> None:
    """Zero-order hold beyond one period is outside what the safety row covers: a command is
    applied for at most command_hold_periods (2.5) periods, even when command_max_age_s is
    longer, then the robot brakes (monotone, the backup policy)."""
    cfg = SimulatorConfig(model="double_integrator", position=(0.0, 0.0, 1.0), rate_hz=50.0,
                          command_max_age_s=0.2, x0=(0.0, 0.0, 1.0, 0.5, 0.0, 0.0))
    assert cfg.command_hold_s() == pytest.approx(0.05)
    sim = Simulation(cfg, None)
    assert sim.set_command({"stamp": 0, "u": [1.0, 0.0, 0.0], "status": "ok"}, now=0.0)
    sim.tick(now=0.04)  # 2 periods old: still applied
    assert not sim.state_body()["braking"] and sim.state_body()["x"][3] > 0.5
    v = sim.state_body()["x"][3]
    sim.tick(now=0.06)  # 3 periods old (younger than command_max_age_s): brake
    assert sim.state_body()["braking"] and sim.status()["stale_ticks"] == 1
    assert sim.state_body()["x"][3] < v
    with pytest.raises(ValueError, match="command_hold_periods"):
        SimulatorConfig(model="double_integrator", command_hold_periods=0.5)
    assert SimulatorConfig(model="double_integrator", rate_hz=1.0).command_hold_s() == pytest.approx(0.2)


def test_the_contact_thread_runs_one_priority_below_the_tick() -> None:
    """Where real-time is allowed: a SCHED_FIFO thread that calls _below_the_tick drops by one
    priority (docs/decisions/0009-contact-check-below-the-tick.md); at normal scheduling nothing changes."""
    import os

    from services.simulator.contact import _below_the_tick

    seen: dict[str, object] = {}

    def probe(prio: int | None) -> None:
        try:
            if prio is not None:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
        except (OSError, AttributeError) as e:
            seen["refused"] = str(e)
            return
        _below_the_tick()
        seen["policy"], seen["prio"] = os.sched_getscheduler(0), os.sched_getparam(0).sched_priority

    for prio, expected in ((None, (os.SCHED_OTHER, 0)), (10, (os.SCHED_FIFO, 9))):
        seen.clear()
        t = threading.Thread(target=probe, args=(prio,))
        t.start()
        t.join(5.0)
        if "refused" in seen:
            pytest.skip(f"real-time scheduling not allowed here: {seen['refused']}")
        assert (seen["policy"], seen["prio"]) == expected
