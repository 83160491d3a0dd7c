"""Inter-robot barrier rows (shared.safety.fleet): the row is the time derivative of the pair
barrier (float64 finite differences against a brute-force reference of the segment distance),
braking meets it, the staleness margin covers the true motion, and closed loops of two and
four robots on head-on and crossing paths never touch (ground truth at every step) and reach
their goals (no deadlock)."""

import math
import multiprocessing
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pytest

from shared.params import Params
from shared.safety.cbf import Row, alpha_s
from shared.safety.dynamics import DoubleIntegrator3D, Drone, nominal_input
from shared.safety.fleet import (
    LANE_IN_M,
    LANE_OUT_M,
    MAX_PAIR_ROWS,
    Neighbour,
    PairTerms,
    accel_bound,
    braking_accel,
    fleet_nominal,
    give_way,
    pair_row,
    pair_rows,
    rows_from_body,
    segment_closest,
    staleness_margin,
)
from shared.safety.qp import ConflictAwareQP
from tests.numdiff import directional

PRM = Params()
R = PRM.r_v
DI = DoubleIntegrator3D()


def fleet_qp(m):
    """The one QP with room for the pair rows, as the controller builds it."""
    return ConflictAwareQP(m, max_hard=MAX_PAIR_ROWS)


def open_space(m):
    """The map row of open space: no constraint (the closed loops here have no map)."""
    return Row(np.zeros(m), -math.inf, math.inf)


def seg_dist_brute(p, d, q, e, n=401):
    f = np.linspace(0, 1, n)
    A = p + np.outer(f, d)
    B = q + np.outer(f, e)
    return float(np.sqrt(((A[:, None, :] - B[None, :, :]) ** 2).sum(-1)).min())


def h_ref(x, nb, prm=PRM, model=DI):
    """The pair barrier from its definition: closest segment points by brute force."""
    a = braking_accel(prm)
    p, v = model.position(x), model.position_velocity(x)
    w = v * np.linalg.norm(v) / (2 * a)
    wj = nb.velocity * np.linalg.norm(nb.velocity) / (2 * a)
    delta = staleness_margin(float(np.linalg.norm(nb.velocity)), nb.age_s, nb.accel_bound, a)
    return seg_dist_brute(p, w, nb.position, wj) - (R + nb.radius + prm.h_margin + delta)


def h_exact(x, nb, prm=PRM, model=DI):
    return pair_row(model, x, R, nb, prm).row.h


@pytest.mark.parametrize("seed", range(8))
def test_segment_closest_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    for _ in range(10):
        p, d, q, e = (rng.normal(size=3) for _ in range(4))
        if seed % 4 == 0:
            e = d * rng.uniform(-2, 2)  # parallel segments
        if seed % 4 == 1:
            d = np.zeros(3)  # a point
        f, g = segment_closest(p, d, q, e)
        assert 0 <= f <= 1 and 0 <= g <= 1
        got = float(np.linalg.norm(p + f * d - q - g * e))
        ref = seg_dist_brute(p, d, q, e, 401)
        assert ref - (np.linalg.norm(d) + np.linalg.norm(e)) / 400 <= got <= ref + 1e-9


def random_pair(rng, moving_self=True):
    p = rng.uniform(-1, 1, 3)
    v = rng.normal(size=3) * rng.uniform(0.2, 1.0) if moving_self else np.zeros(3)
    q = p + rng.normal(size=3) * rng.uniform(0.6, 2.0)
    vj = rng.normal(size=3) * rng.uniform(0.0, 0.8)
    nb = Neighbour("r1", q, vj, R, float(rng.uniform(0, 0.2)), accel_bound(PRM))
    return np.concatenate([p, v]), nb


@pytest.mark.parametrize("seed", range(10))
def test_row_is_the_derivative_of_the_pair_barrier(seed):
    """A_row u - b - gamma alpha(h)/2 = d/dt h along x' = f + g u (the neighbour held), by
    central differences of h (closest points by the closed form; its value checked against
    brute force)."""
    rng = np.random.default_rng(100 + seed)
    model = DoubleIntegrator3D()
    n_checked = 0
    for _ in range(40):
        x, nb = random_pair(rng)
        pr = pair_row(model, x, R, nb, PRM)
        assert pr.row.h == pytest.approx(h_ref(x, nb), abs=3e-3)
        if not (0.0 < pr.f_star) or not math.isfinite(pr.row.b):
            continue
        u = rng.uniform(-2, 2, 3)
        xdot = model.f(x) + model.g(x) @ u
        fd = directional(lambda y, nb=nb: h_exact(y, nb), x, xdot, 1e-6)
        pred = float(pr.row.A @ u - pr.row.b) - 0.5 * PRM.gamma_s * alpha_s(pr.row.h, PRM.a_max, PRM.alpha_h0)
        assert fd == pytest.approx(pred, rel=1e-5, abs=1e-6)
        n_checked += 1
    assert n_checked >= 10


@pytest.mark.parametrize("model", [DoubleIntegrator3D(), Drone()], ids=lambda m: m.name)
def test_braking_meets_every_pair_row(model):
    rng = np.random.default_rng(7)
    met = 0
    for _ in range(400):
        x6, nb = random_pair(rng, moving_self=rng.uniform() < 0.9)
        x = x6 if model.n == 6 else np.concatenate([x6, [rng.uniform(-3, 3)]])
        pr = pair_row(model, x, R, nb, PRM)
        if pr.row.h < 0.0:
            continue
        ub = model.brake(x, PRM)
        assert float(pr.row.A @ ub) >= pr.row.b - 1e-9, (x, nb, pr)
        met += 1
    assert met > 150


def test_staleness_margin_covers_the_true_motion():
    """From a stale state, the true stopping segment after tau (any input within the bound)
    lies within delta(tau): the stale barrier is never above the true one."""
    rng = np.random.default_rng(3)
    model = DoubleIntegrator3D()
    abar = accel_bound(PRM)
    for _ in range(300):
        x_self, nb0 = random_pair(rng)
        tau = float(rng.uniform(0.0, 0.3))
        xj = np.concatenate([nb0.position, nb0.velocity])
        steps = 30
        u = rng.normal(size=3)
        u *= abar / np.linalg.norm(u) * rng.uniform(0.5, 1.0)
        for _k in range(steps):  # a worst-ish constant or switching input of norm <= abar
            if rng.uniform() < 0.2:
                u = -u
            xj = model.step(xj, u, tau / steps)
        stale = Neighbour("r1", nb0.position, nb0.velocity, R, tau, abar)
        true = Neighbour("r1", xj[:3], xj[3:], R, 0.0, abar)
        assert h_exact(x_self, stale) <= h_exact(x_self, true) + 1e-12


def test_rows_travel_and_are_checked():
    model = DoubleIntegrator3D()
    x, nb = random_pair(np.random.default_rng(1))
    prs = pair_rows(model, x, R, [nb], PRM)
    body = {"pair_A": np.array([p.row.A for p in prs]), "pair_b": np.array([p.row.b for p in prs]),
            "pair_h": np.array([p.row.h for p in prs]), "pair_n": np.array([p.normal for p in prs]),
            "pair_lower": [True for _ in prs]}
    got = rows_from_body(body, 3)
    assert len(got.rows) == len(prs) == 1 and got.lower == [True] and got.positions is None  # an older body
    full = {**body, "pair_p": np.array([nb.position]), "pair_v": np.array([nb.velocity]), "pair_robots": ["r1"]}
    got = rows_from_body(full, 3)
    np.testing.assert_array_equal(got.positions, [nb.position])
    assert got.robots == ["r1"]
    assert rows_from_body({}, 3) is None
    for bad in ({**body, "pair_A": np.ones((1, 4))}, {**body, "pair_h": np.array([np.nan])},
                {**body, "pair_A": np.ones((20, 3))}, {**body, "pair_lower": None},
                {**full, "pair_p": np.ones((2, 3))}, {**full, "pair_v": np.array([[np.inf, 0, 0]])},
                {**full, "pair_robots": []}):
        with pytest.raises(ValueError):
            rows_from_body(bad, 3)


# ----------------------------------------------------------------------- closed loops


def fleet_loop(starts, goals, steps=1500, dt=0.02, model=None, delay_ticks=1, prm=PRM, rule="give_way",
               arrive_m=0.1, pinned=()):
    """N robots, each filtered against the others' states `delay_ticks` old (rows, the
    nominal rule, the QP with the pair rows hard, as the controller does: shared.safety.fleet.fleet_filter); the
    ground truth is float64 states. Returns the smallest true centre distance minus both radii
    over every step, the final positions, the statuses and each robot's arrival time (first
    within arrive_m of its goal; None if never). rule: "give_way", "keep_right" (the nudge of
    before: no neighbour states), "none" (rows only). Robots in `pinned` get the zero input
    (a fault, or a stone it cannot leave: it stays where it is)."""
    model = model or DoubleIntegrator3D()
    n = len(starts)
    xs = [model.state_from(np.asarray(s, dtype=np.float64)) for s in starts]
    hist = [[x.copy()] for x in xs]
    qps = [fleet_qp(model.m) for _ in range(n)]
    lo, hi = model.u_bounds(prm)
    min_gap = math.inf
    statuses = []
    arrived = [None] * n
    for step in range(steps):
        us = []
        for i in range(n):
            x = xs[i]
            nbs = []
            for j in range(n):
                if j == i:
                    continue
                xj = hist[j][max(0, len(hist[j]) - 1 - delay_ticks)]
                nbs.append(Neighbour(f"r{j}", xj[:3].copy(), xj[3:6].copy(), R, (delay_ticks + 1) * dt,
                                     accel_bound(prm)))
            prs = pair_rows(model, x, R, nbs, prm)
            by_id = {nb.robot: nb for nb in nbs}
            u_ref = nominal_input(model, x, goals[i], prm)
            pairs = PairTerms([p.row for p in prs], [p.normal for p in prs], [p.row.h for p in prs],
                              [int(p.robot[1:]) < i for p in prs],
                              np.array([by_id[p.robot].position for p in prs]).reshape(-1, 3),
                              np.array([by_id[p.robot].velocity for p in prs]).reshape(-1, 3),
                              [p.robot for p in prs])
            if rule == "keep_right":
                pairs = pairs._replace(positions=None, velocities=None)
            u_nom = fleet_nominal(model, x, u_ref, pairs, prm, goals[i])[0] if rule != "none" else u_ref
            res = qps[i].solve(u_nom, open_space(model.m), lo, hi, brake=model.brake(x, prm), hard=pairs.rows)
            statuses.append(res.status)
            us.append(np.zeros(model.m) if i in pinned else res.u)
        for i in range(n):
            xs[i] = model.step(xs[i], us[i], dt)
            hist[i].append(xs[i].copy())
            if arrived[i] is None and float(np.linalg.norm(xs[i][:3] - goals[i])) < arrive_m:
                arrived[i] = (step + 1) * dt
        for i in range(n):
            for j in range(i + 1, n):
                min_gap = min(min_gap, float(np.linalg.norm(xs[i][:3] - xs[j][:3])) - 2 * R)
    return min_gap, [x[:3] for x in xs], statuses, arrived


def free_flight_time(start, goal, model=None, dt=0.02):
    """The time one robot alone takes from start to within 0.1 m of goal (same nominal)."""
    _, _, _, arrived = fleet_loop([start], [np.asarray(goal, dtype=np.float64)], steps=2000, dt=dt, model=model)
    assert arrived[0] is not None
    return arrived[0]


def fleet_case(case):
    z = 1.0
    if case == "head_on":
        starts, goals = [(-2, 0, z), (2, 0, z)], [(2, 0, z), (-2, 0, z)]
    elif case == "head_on_offset":
        starts, goals = [(-2, 0.05, z), (2, 0, z)], [(2, 0.05, z), (-2, 0, z)]
    elif case == "head_on_long":
        starts, goals = [(-4, 0, z), (4, 0, z)], [(4, 0, z), (-4, 0, z)]
    elif case == "crossing":
        starts, goals = [(-2, 0, z), (0, -2, z)], [(2, 0, z), (0, 2, z)]
    elif case == "crossing_low_first":  # the lower-priority robot is nearer the crossing
        starts, goals = [(-2.5, 0, z), (0, -1.8, z)], [(2.5, 0, z), (0, 2.5, z)]
    elif case == "overtake":  # same lane, the faster-arriving one behind
        starts, goals = [(-3, 0, z), (-1.5, 0, z)], [(3, 0, z), (1.5, 0.0, z)]
    elif case == "swap4":
        starts = [(2 * math.cos(a), 2 * math.sin(a), z) for a in np.arange(4) * math.pi / 2]
        goals = [(-s[0], -s[1], z) for s in starts]
    elif case == "swap8":  # the benchmark's circle (deploy.fleet.CIRCLE's radius and phase), open space
        starts = [(1.8 * math.cos(a + 0.26), 1.8 * math.sin(a + 0.26), z) for a in np.arange(8) * math.pi / 4]
        goals = [(-s[0], -s[1], z) for s in starts]
    else:
        raise AssertionError(case)
    return starts, [np.array(g, dtype=np.float64) for g in goals]


CASES = ["head_on", "head_on_offset", "head_on_long", "crossing", "crossing_low_first", "overtake", "swap4"]


SLACK_S = 4.0  # [s] per higher-priority robot met: the time to leave its lane and re-accelerate


@pytest.mark.parametrize("model", [DoubleIntegrator3D(), Drone()], ids=lambda m: m.name)
@pytest.mark.parametrize("case", CASES)
def test_fleet_closed_loop_never_touches_and_arrives_in_bounded_time(case, model):
    """Ground truth (float64 states) at every step: no pair touches (centre distance >= 2 r_v);
    robot k gets within 0.1 m of its goal by 1.5 x its free-flight time + k SLACK_S (k: the
    higher-priority robots it meets; in these cases every path meets every other, so k is its
    rank), and is within 0.2 m at the end (it stays there)."""
    starts, goals = fleet_case(case)
    t_free = [free_flight_time(s, g, model=model) for s, g in zip(starts, goals, strict=True)]
    bound = [1.5 * t + k * SLACK_S for k, t in enumerate(t_free)]
    steps = int(math.ceil((max(bound) + 3.0) / 0.02))
    min_gap, finals, statuses, arrived = fleet_loop(starts, goals, steps=steps, model=model)
    assert min_gap >= 0.0, f"robots touched: gap {min_gap:.4f} m"
    for i, (f, g) in enumerate(zip(finals, goals, strict=True)):
        assert arrived[i] is not None, (case, i, finals)
        assert arrived[i] <= bound[i], (case, i, arrived[i], t_free[i])
        assert float(np.linalg.norm(f - g)) < 0.2, (case, finals)


def test_eight_way_swap_never_touches_and_arrives_in_bounded_time():
    """The benchmark's eight-way swap through one centre, in open space (double integrator):
    the same checks and bound as above, with fresh states and with states 0.1 s old."""
    starts, goals = fleet_case("swap8")
    t_free = free_flight_time(starts[0], goals[0])  # the same distance for all
    bound = [1.5 * t_free + k * SLACK_S for k in range(8)]
    steps = int((max(bound) + 3.0) / 0.02)
    delays = (1, 5)
    # the two loops are independent and CPU-bound: one process each (the suite runs on one core
    # of two; spawned, not forked from a process that may hold other tests' threads); the same
    # fleet_loop, the same steps, the same checks on each result
    with ProcessPoolExecutor(len(delays), mp_context=multiprocessing.get_context("spawn")) as pool:
        jobs = [pool.submit(fleet_loop, starts, goals, steps=steps, delay_ticks=d) for d in delays]
        runs = [j.result() for j in jobs]
    for delay, (min_gap, finals, _, arrived) in zip(delays, runs, strict=True):
        assert min_gap >= 0.0, (delay, min_gap)
        for i, (f, g) in enumerate(zip(finals, goals, strict=True)):
            assert arrived[i] is not None and arrived[i] <= bound[i], (delay, i, arrived, t_free)
            assert float(np.linalg.norm(f - g)) < 0.2


def test_fleet_closed_loop_with_stale_states_never_touches():
    """States 5 ticks (0.1 s) old: the margin keeps the pair apart, the goals are still reached."""
    for case in ("crossing", "head_on"):
        starts, goals = fleet_case(case)
        min_gap, finals, _, arrived = fleet_loop(starts, goals, steps=2000, delay_ticks=5)
        assert min_gap >= 0.0, case
        assert all(a is not None for a in arrived), (case, finals)
        for f, g in zip(finals, goals, strict=True):
            assert float(np.linalg.norm(f - g)) < 0.2


def test_fleet_qp_brakes_when_rows_conflict():
    model = DoubleIntegrator3D()
    lo, hi = model.u_bounds(PRM)
    x = np.array([0, 0, 1, 0.5, 0, 0.0])
    rows = [Row(np.array([1.0, 0, 0]), 1.5, 0.1), Row(np.array([-1.0, 0, 0]), 1.5, 0.1)]
    for safety, hard in ((open_space(3), rows), (rows[0], rows[1:])):  # two pair rows, or map row and pair row
        res = fleet_qp(3).solve(np.zeros(3), safety, lo, hi, brake=model.brake(x, PRM), hard=hard)
        assert res.status == "safety_infeasible"
        np.testing.assert_allclose(res.u, model.brake(x, PRM))


def test_without_the_rule_head_on_deadlocks_and_without_rows_collides():
    """The rule is needed: with the rows alone two robots head-on stop nose to nose for good
    (safe, but neither arrives); without the rows they collide."""
    starts, goals = fleet_case("head_on")
    gap, finals, _, arrived = fleet_loop(starts, goals, rule="none")
    assert gap >= 0.0
    assert arrived == [None, None]
    assert all(float(np.linalg.norm(f - g)) > 1.0 for f, g in zip(finals, goals, strict=True))
    import sys
    here = sys.modules[__name__]
    saved = here.pair_rows
    try:
        here.pair_rows = lambda *a, **k: []
        gap, _, _, _ = fleet_loop(starts, goals, rule="none")
    finally:
        here.pair_rows = saved
    assert gap < 0.0


@pytest.mark.parametrize("speed", [0.5, 0.5 * math.sqrt(2.0)])
def test_lane_keeps_the_passing_row_slack(speed):
    """The liveness sketch's premise: a robot cruising past a neighbour at rest LANE_IN_M
    beside its line (state 0.04 s old) never has its half-row bind: the row holds with zero
    acceleration at every along-track distance, so the QP returns its nominal."""
    model = DoubleIntegrator3D()
    for L in np.linspace(-1.0, 6.0, 701):
        x = np.array([-L, 0.0, 1.0, speed, 0.0, 0.0])
        nb = Neighbour("r1", np.array([0.0, LANE_IN_M, 1.0]), np.zeros(3), R, 0.04, accel_bound(PRM))
        pr = pair_row(model, x, R, nb, PRM)
        assert pr.row.h > 0.0
        assert float(pr.row.A @ np.zeros(3)) >= pr.row.b, (L, pr)


def test_give_way_targets():
    z = 1.0
    me = np.array([1.0, 0.0, z])
    coming = ("r0", np.array([-1.0, 0.0, z]), np.array([0.4, 0.0, 0.0]))  # along +x, towards me
    # head-on in the lane: out to LANE_OUT_M on j's left, abeam (its goal is behind j, but it is still inside)
    gw = give_way(me, np.array([-3.0, 0.0, z]), [coming])
    assert gw is not None and gw.kind == "lane" and gw.robot == "r0"
    np.testing.assert_allclose(gw.target, [1.0, LANE_OUT_M, z])
    # out of the lane, goal behind j: along the lane's edge towards it
    gw = give_way(np.array([1.0, 0.8, z]), np.array([-3.0, 0.0, z]), [coming])
    np.testing.assert_allclose(gw.target, [-3.0, LANE_OUT_M, z])
    # outside, the goal across the lane: wait at the edge, abeam
    gw = give_way(np.array([1.0, -2.0, z]), np.array([1.0, 2.0, z]), [coming])
    np.testing.assert_allclose(gw.target, [1.0, -LANE_OUT_M, z])
    # outside and staying on its side, behind j, or beyond its lane's reach: no way owed
    assert give_way(np.array([1.0, -2.0, z]), np.array([3.0, -1.5, z]), [coming]) is None
    assert give_way(np.array([-1.5, 0.0, z]), np.array([-3.0, 0.0, z]), [coming]) is None
    assert give_way(np.array([3.0, 0.0, z]), np.array([-3.0, 0.0, z]), [coming]) is None
    # a post (j at rest) on the line to the goal: pass beside it, on the right when dead ahead
    post = ("r0", np.array([0.0, 0.0, z]), np.zeros(3))
    gw = give_way(np.array([-1.0, 0.0, z]), np.array([2.0, 0.0, z]), [post])
    assert gw.kind == "post"
    np.testing.assert_allclose(gw.target, [0.0, -LANE_OUT_M, z])
    gw = give_way(np.array([-1.0, 0.2, z]), np.array([2.0, 0.2, z]), [post])  # j right of the line: pass left
    np.testing.assert_allclose(gw.target, [0.0, LANE_OUT_M, z])
    assert give_way(np.array([-1.0, 0.8, z]), np.array([2.0, 0.8, z]), [post]) is None  # clears it
    assert give_way(np.array([1.0, 0.0, z]), np.array([2.0, 0.0, z]), [post]) is None  # passed: behind
    # of two conflicts the nearer wins
    near = ("r1", np.array([0.5, 0.0, z]), np.array([0.4, 0.0, 0.0]))
    assert give_way(me, np.array([-3.0, 0.0, z]), [coming, near]).robot == "r1"


def test_a_pinned_lower_robot_is_passed_not_waited_for(monkeypatch):
    """r1 (lower priority) sits on r0's line and cannot move (pinned: zero input). r0 passes
    beside it (a post) and arrives in bound, with no touch at any step; when only higher robots
    are posts (the rule without that case), r0 stops in front of it for good."""
    import shared.safety.fleet as fleet_mod

    starts, goals = [(-2.0, 0.0, 1.0), (0.0, 0.05, 1.0)], [np.array((2.0, 0.0, 1.0)), np.array((0.0, 0.05, 1.0))]
    t_free = free_flight_time(starts[0], goals[0])
    min_gap, finals, _, arrived = fleet_loop(starts, goals, steps=int((1.5 * t_free + SLACK_S + 3) / 0.02),
                                             pinned={1})
    assert min_gap >= 0.0, min_gap
    assert arrived[0] is not None and arrived[0] <= 1.5 * t_free + SLACK_S, (arrived, t_free)
    assert float(np.linalg.norm(finals[1] - goals[1])) < 1e-9  # it really did not move
    original = fleet_mod.give_way
    monkeypatch.setattr(fleet_mod, "give_way", lambda p, g, higher, lower=None, **k: original(p, g, higher, **k))
    min_gap, finals, _, arrived = fleet_loop(starts, goals, steps=int((1.5 * t_free + SLACK_S + 3) / 0.02),
                                             pinned={1})
    assert min_gap >= 0.0
    assert arrived[0] is None and float(np.linalg.norm(finals[0] - goals[0])) > 1.0


def test_fleet_qp_with_one_row_is_the_closed_form_projection():
    """No robot near (pair rows absent, or at rest with no authority: b = -inf): the QP has the map
    row alone and solves it in closed form; it equals the proxsuite path (closed_form=False), and
    an unattainable row still gives the brake."""
    rng = np.random.default_rng(11)
    fast, slow = fleet_qp(3), ConflictAwareQP(3, max_hard=MAX_PAIR_ROWS, closed_form=False)
    lo, hi = DI.u_bounds(PRM)
    brake = np.array([0.3, -0.2, 0.0])
    for k in range(300):
        u_ref = rng.normal(0, 2.0, 3)
        A = rng.normal(size=3)
        b = float(np.maximum(A * lo, A * hi).sum()) - rng.uniform(0.0, 3.0)
        idle = [Row(np.zeros(3), -math.inf, 0.5)] * (k % 3)  # pair rows at rest, h >= 0: inactive
        a = fast.solve(u_ref, Row(A, b, 0.1), lo, hi, brake=brake, hard=idle)
        c = slow.solve(u_ref, Row(A, b, 0.1), lo, hi, brake=brake, hard=idle)
        assert a.status == "ok" and a.extra.get("closed_form") and a.safety_residual >= -1e-9 * max(1.0, abs(b))
        if c.status == "ok":
            np.testing.assert_allclose(a.u, c.u, atol=2e-6)
    A = np.array([1.0, 0.0, 0.0])
    out = fast.solve(np.zeros(3), Row(A, float(hi[0]) + 1.0, 0.1), lo, hi, brake=brake)
    assert out.status == "safety_infeasible" and np.array_equal(out.u, np.clip(brake, lo, hi))
    # a NaN nominal never comes back "ok": the brake (with the map row alone, and with a pair row)
    for hard in ([], [Row(np.array([0.0, 1.0, 0.0]), -1.0, 0.3)]):
        out = fast.solve(np.array([np.nan, 0.0, 0.0]), Row(A, -1.0, 0.1), lo, hi, brake=brake, hard=hard)
        assert out.status != "ok" and np.array_equal(out.u, np.clip(brake, lo, hi))
