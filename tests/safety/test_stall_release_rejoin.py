"""A unicycle the perception rows left facing a wall is freed by rejoining its route while the stall
release holds (issue 34 item 4; shared.planning.tracker.PathTracker.step(rejoin=True),
shared.safety.filter.StallRelease.released; docs/design/perception.md, the unicycle paragraph).

The closed loop is the library's own: the tracker's u_ref, the first-order safety row of an analytic
disc (h = |p - c| - R), filter_input's QP, the exact unicycle step. The robot starts where the
random-family seeds jammed (procedural 5, 16 and 24): 0.2 m off a straight route, on the obstacle's
side, at h = h_margin, facing the tracker's carrot, whose chord cuts into the disc."""

from __future__ import annotations

import math

import numpy as np

from shared.params import Params
from shared.planning.path import Plan
from shared.planning.tracker import PathTracker
from shared.safety.barrier import BarrierValue
from shared.safety.cbf import MAX_BACKUP_ROWS, first_order_row
from shared.safety.dynamics import Drone, Unicycle
from shared.safety.filter import StallRelease, filter_input
from shared.safety.qp import ConflictAwareQP

PRM = Params()
DT = 0.02
CENTRE, RADIUS = np.array([1.0, 0.55, 0.5]), 0.4  # the route y = 0 passes it at 0.15 m


def _route() -> Plan:
    x = np.arange(-1.0, 3.0 + 1e-9, 0.05)
    pts = np.c_[x, np.zeros_like(x), np.full_like(x, 0.5)]
    s = x - x[0]
    return Plan(True, "", "", pts, s, np.full(len(x), 0.3), 0.15, 0.0, 0.0, 0)


def _barrier(p: np.ndarray) -> BarrierValue:
    d = p - CENTRE
    d[2] = 0.0
    r = float(np.linalg.norm(d))
    return BarrierValue(r - RADIUS, d / r, np.zeros((3, 3)), r - RADIUS, 1, 0.0)


def _jammed_start(model: Unicycle, tracker: PathTracker) -> np.ndarray:
    """On h = h_margin, 0.2 m off the route, facing the carrot (the fixed point v = 0, omega = 0)."""
    y = 0.2
    dx = math.sqrt((RADIUS + PRM.h_margin) ** 2 - (CENTRE[1] - y) ** 2)
    x = np.array([CENTRE[0] - dx, y, 0.0])
    carrot = tracker.step(model, x).carrot
    x[2] = math.atan2(carrot[1] - y, carrot[0] - x[0])
    tracker.index = 0
    return x


def _loop(rejoin_on_release: bool, seconds: float = 14.0) -> tuple[np.ndarray, float, int]:
    """(final state, min h over the run, releases)."""
    model = Unicycle(height=0.5)
    tracker = PathTracker(_route(), PRM)
    qp = ConflictAwareQP(model.m, max_hard=MAX_BACKUP_ROWS)
    release = StallRelease()
    x = _jammed_start(model, tracker)
    h_min = math.inf
    for k in range(int(seconds / DT)):
        p = model.position(x)
        release.use_rows(k * DT, p)
        tp = tracker.step(model, x, rejoin=rejoin_on_release and release.released)
        bv = _barrier(p)
        h_min = min(h_min, bv.h)
        row, _ = first_order_row(model, x, bv, PRM)
        res, _, _ = filter_input(model, qp, x, tp.u_ref, row, PRM)
        x = model.step(x, res.u, DT)
        if tp.remaining < 0.1:
            break
    return x, h_min, release.releases


def test_the_start_is_the_jam_the_release_alone_does_not_free() -> None:
    # today's rule (rows released, the tracker unchanged): the robot never moves
    x0 = _jammed_start(Unicycle(height=0.5), PathTracker(_route(), PRM))
    x, h_min, releases = _loop(rejoin_on_release=False)
    assert releases >= 2
    assert float(np.hypot(*(x[:2] - x0[:2]))) < 0.02
    assert h_min >= PRM.h_margin - 1e-6


def test_rejoining_while_released_reaches_the_end_safely() -> None:
    x, h_min, releases = _loop(rejoin_on_release=True)
    assert x[0] > 2.8 and abs(x[1]) < 0.1, x  # at the route's end
    assert releases == 1
    assert h_min >= PRM.h_margin - 1e-6  # the safety row kept the margin all along


def test_rejoin_aims_back_at_the_route_and_leaves_the_drone_alone() -> None:
    model = Unicycle(height=0.5)
    tracker = PathTracker(_route(), PRM)
    x = _jammed_start(model, tracker)
    plain, back = tracker.step(model, x), tracker.step(model, x, rejoin=True)
    assert plain.carrot[0] - x[0] > 0.5  # the carrot 0.65 m ahead, across the disc's side
    assert abs(back.carrot[0] - x[0]) < 0.05 and back.u_ref[1] < -0.5  # the nearest sample: turn right, down
    on_route = np.array([0.0, 0.0, 0.0])
    assert abs(PathTracker(_route(), PRM).step(model, on_route, rejoin=True).carrot[0] - 0.15) < 0.051  # 0.15 ahead
    drone = Drone()  # its carrot already shrinks with its speed: rejoin changes nothing
    xd = drone.state_from(np.array([0.786, 0.2, 0.5]), 0.0)
    xd[3] = 0.4
    a, b = PathTracker(_route(), PRM).step(drone, xd), PathTracker(_route(), PRM).step(drone, xd, rejoin=True)
    assert np.array_equal(a.u_ref, b.u_ref) and np.array_equal(a.carrot, b.carrot)


def test_released_follows_use_rows() -> None:
    rel = StallRelease(window_s=1.0, min_progress_m=0.1, hold_s=1.0)
    assert not rel.released
    trace = []
    for k in range(30):
        answer = rel.use_rows(0.1 * k, np.zeros(3))
        trace.append((answer, rel.released))
    assert all(released == (not answer) for answer, released in trace)
    assert any(released for _, released in trace) and not trace[0][1]
    rel.use_rows(5.0, np.zeros(3), active=False)  # no goal: never released
    assert not rel.released
    rel.reset()
    assert not rel.released
