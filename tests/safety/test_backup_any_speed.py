"""Issue 29: the backup-set row at any speed the state can have.

The layouts (benchmarks.adversarial builds them; point splats, float64 brute force judges):
  - two minima: a lateral graze at the middle of the stopping segment and a splat just past its
    end, both at h_bk ~ +1 mm (the one-row backup CBF let the stopping point be pushed into the
    second: -7.7 cm at 2 m/s, -11.7 cm at 3 m/s);
  - between samples: a graze midway between two of the old 16 fixed samples, and a splat past
    the stopping point (the old row read the graze 1.5 cm too high at 3 m/s and ran into the end
    splat: -6.9 / -10.8 cm).
Closed loops at 50 Hz with a full-forward nominal; h_s is judged at every tick and at 4 points
of the exact zero-order-hold flow within each. Then: the certificate at every tick of a loop,
every backup row against finite differences and braking, and adversarial loops on the donut x20
at up to 6 m/s.
"""

import math

import numpy as np
import pytest

from benchmarks.adversarial import (
    MODEL,
    between_samples_layout,
    closed_loop,
    dense_h,
    dip_bound,
    point_map,
    run_episodes,
    two_minima_layout,
)
from shared.maps.data import data_path
from shared.maps.scenes.trained import DONUT_PLY_NAME, load_donut
from shared.params import Params
from shared.safety.barrier import BruteForceBarrier, SafetyBarrier
from shared.safety.cbf import (
    BACKUP_SLACK,
    BACKUP_TOL,
    alpha_s,
    backup_floor,
    backup_margin,
    backup_row,
    safety_terms,
)
from shared.safety.dynamics import Drone
from shared.safety.filter import SafetyFilter
from shared.safety.perception_rows import Directions, perception_rows
from tests.numdiff import directional

PRM = Params()
SPEEDS = (0.5, 1.0, 2.0, 3.0)


def _steps(v0: float) -> int:
    return int(v0 / 0.04) + 40  # past the stop at full braking, and some


@pytest.mark.parametrize("v0", SPEEDS)
def test_two_minima_full_forward_keeps_h_s_nonnegative_between_ticks(v0):
    sm, x0 = two_minima_layout(v0, PRM)
    loop = closed_loop(sm, x0, PRM, _steps(v0))
    assert loop.min_h_between >= 0.0, f"v0 {v0}: min h_s {loop.min_h_between:+.4f} m"
    assert loop.statuses.get("ok", 0) == sum(loop.statuses.values())  # the QP stays feasible


@pytest.mark.parametrize("v0", SPEEDS)
def test_a_graze_between_old_samples_keeps_h_s_nonnegative_between_ticks(v0):
    sm, x0 = between_samples_layout(v0, PRM, depth=0.001, end=0.01)
    loop = closed_loop(sm, x0, PRM, _steps(v0))
    assert loop.min_h_between >= 0.0, f"v0 {v0}: min h_s {loop.min_h_between:+.4f} m"


def test_a_dip_the_old_samples_missed_is_seen_and_avoided_at_3_m_s():
    """Densely h_bk = -1.23 cm (the graze dips below the margin); the robot, still 1 m short of
    it, steers round it."""
    sm, x0 = between_samples_layout(3.0, PRM, depth=-0.0123, end=0.01)
    fast = SafetyBarrier(sm, PRM.eps, PRM.beta, PRM.r_v)
    bf = BruteForceBarrier(sm, PRM.eps, PRM.beta, PRM.r_v)
    dense = float(dense_h(bf, x0, PRM)[1].min()) - PRM.h_margin
    terms = backup_row(MODEL, x0, fast, fast.evaluate(x0[:3]), PRM)
    assert dense - 1e-6 <= terms.h_bk <= dense + BACKUP_TOL + 1e-6  # old: +0.0029 against -0.0123
    loop = closed_loop(sm, x0, PRM, _steps(3.0))
    assert loop.min_h_between >= 0.0, f"min h_s {loop.min_h_between:+.4f} m"


@pytest.mark.parametrize("layout", ["two_minima", "between_samples"])
def test_the_certificate_holds_at_every_tick(layout):
    """true min_f h_s(q(f)) >= sampled h_bk - tol - slack h_bk^+ at every tick of a 3 m/s loop."""
    v0 = 3.0
    sm, x = two_minima_layout(v0, PRM) if layout == "two_minima" else between_samples_layout(v0, PRM, end=0.01)
    filt = SafetyFilter(MODEL, SafetyBarrier(sm, PRM.eps, PRM.beta, PRM.r_v), PRM)
    bf = BruteForceBarrier(sm, PRM.eps, PRM.beta, PRM.r_v)
    checked = 0
    for k in range(_steps(v0)):
        s = float(np.linalg.norm(x[3:]))
        res = filt.step(x, 2.0 * x[3:] / max(s, 1e-9))
        h_bk = res.info["h_bk"]
        if s > 0.05 and k % 2 == 0:
            dense = float(dense_h(bf, x, PRM, 1201)[1].min()) - PRM.h_margin
            allowed = BACKUP_TOL + BACKUP_SLACK * max(h_bk, 0.0) + 1e-6
            assert dense >= h_bk - allowed, f"tick {k}: dense {dense:+.5f}, h_bk {h_bk:+.5f}"
            checked += 1
        x = MODEL.step(x, res.u, 0.02)
    assert checked > 15


def _states_near(sm, rng, n, speeds):
    """States near the layouts' splats, moving at the given speeds in random directions."""
    means = sm.means.astype(np.float64)
    out = []
    for _ in range(n):
        p = means[rng.integers(len(means))] + rng.normal(size=3) * 0.4
        v = rng.normal(size=3)
        out.append(np.concatenate([p, v / np.linalg.norm(v) * rng.choice(speeds)]))
    return out


def test_braking_meets_every_backup_row_and_the_primary_row_is_the_derivative():
    """At states near the layouts (speeds 0.5-6 m/s): braking at a_max meets every hard row
    wherever h_bk >= 0 (so the QP stays feasible), and the primary row is d/dt h_bk by central
    differences of the dense h_bk along the flow."""
    rng = np.random.default_rng(29)
    a = min(PRM.a_max, PRM.u_max_accel)
    met = fd_checked = 0
    for v0 in (1.0, 3.0):
        for sm, _ in (two_minima_layout(v0, PRM), between_samples_layout(v0, PRM, end=0.01)):
            fast = SafetyBarrier(sm, PRM.eps, PRM.beta, PRM.r_v)
            bf = BruteForceBarrier(sm, PRM.eps, PRM.beta, PRM.r_v)
            for x in _states_near(sm, rng, 60, (0.5, 1.0, 2.0, 3.0, 6.0)):
                terms = safety_terms(MODEL, x, fast, PRM)
                if terms.mode != "backup" or terms.h_bk < 0.0:
                    continue
                u_b = -a * x[3:] / np.linalg.norm(x[3:])
                for row in (terms.row, *terms.extra):
                    assert float(row.A @ u_b) >= row.b - 1e-9
                met += 1
                if fd_checked < 6 and np.linalg.norm(x[3:]) <= 3.0 and terms.h_bk < 0.3:
                    u = rng.uniform(-2.0, 2.0, 3)
                    xdot = MODEL.f(x) + MODEL.g(x) @ u
                    fd = directional(lambda xx, bf=bf: float(dense_h(bf, xx, PRM, 8001)[1].min()), x, xdot, 1e-4)
                    rate = terms.row.A @ u - terms.row.b - PRM.gamma_s * alpha_s(terms.h_bk, PRM.a_max, PRM.alpha_h0)
                    assert rate == pytest.approx(fd, abs=0.03 * (1 + abs(fd)))
                    fd_checked += 1
    assert met > 50 and fd_checked >= 4


@pytest.mark.skipif(not data_path(DONUT_PLY_NAME).exists(), reason="the donut PLY (SPLATPILOT_DATA) is missing")
def test_adversarial_loops_on_the_donut_up_to_6_m_s():
    """Start near the donut x20 aimed at a splat at up to 6 m/s; full acceleration at it, through
    it, bang-bang. Brute force between ticks: no contact, and h_s stays above the documented floor
    h_margin - BACKUP_TOL - the sampled-data margin (docs/design/maths.md)."""
    sm = load_donut()
    eps = run_episodes(sm, PRM, 6, 6.0, 40, seed=3, sub=2)
    assert len(eps) >= 5
    worst = min(e["min_h_between"] for e in eps)
    floor, lip = backup_floor(SafetyBarrier(sm, PRM.eps, PRM.beta, PRM.r_v), 0.02, PRM)
    assert floor == pytest.approx(PRM.h_margin - backup_margin(0.02, PRM.u_max_accel, PRM.a_max, lip))
    assert 0.0 <= floor < PRM.h_margin - 0.006  # the donut's G(0) = 5.58: +1.9 mm
    assert not any(e["contact"] for e in eps) and worst >= floor, f"min h_s {worst:+.4f} m"
    assert max(e["max_grad"] for e in eps) <= lip  # the derived bound holds where the loops went
    # the premise of that floor: the sampled h_bk at the ticks >= -TOL - G a dt^2/8 (backup_shield)
    assert min(e["min_h_bk"] for e in eps) >= dip_bound(lip, PRM), [round(e["min_h_bk"], 4) for e in eps]


def test_a_direction_behind_the_camera_still_turns_the_drone():
    """Item 5: d_eta (and d_pi) exactly behind the camera gave the rows a yaw coefficient 0, and
    h_eta moved only through round-off; the fallback turn makes the camera reach the cone."""
    drone = Drone()
    prm = Params(w_pi=100.0, w_eta=100.0)
    x = drone.state_from(np.zeros(3), heading=0.0)
    behind = np.array([-1.0, 0.0, 0.0])
    rp, re = perception_rows(drone, x, Directions(behind, behind, 1.0), prm)
    assert abs(re.A[3]) > 0.05 and abs(rp.A[3]) > 0.05 and re.b > 0.0  # was exactly 0
    sm = point_map(np.array([[30.0, 30.0, 30.0]]))  # nothing near
    filt = SafetyFilter(drone, SafetyBarrier(sm, prm.eps, prm.beta, prm.r_v), prm)
    for _ in range(250):  # 5 s at 50 Hz, omega <= omega_max
        res = filt.step(x, np.zeros(4), Directions(behind, behind, 1.0))
        x = drone.step(x, res.u, 0.02)
    assert float(drone.heading(x) @ behind) >= math.cos(prm.phi_max) - 0.01  # at the cone (h_eta -> 0-)
