"""ConflictAwareQP with further hard rows (a fleet robot's pair rows, `hard=`): against an
independent proxsuite solve of the plain problem (min 1/2 |u - u_ref|^2, all rows hard, the box)
and against the KKT conditions, with and without the perception rows; a row whose b is not
finite is inactive, and a conflict between hard rows brakes ("safety_infeasible")."""

import math

import numpy as np
import proxsuite
import pytest

from shared.safety.cbf import Row
from shared.safety.qp import ConflictAwareQP
from tests.safety.test_qp_filter import kkt_residuals

K = 8


def plain_qp(u_ref, rows, lo, hi):
    """min 1/2 |u - u_ref|^2 s.t. A_k u >= b_k, lo <= u <= hi: a new dense proxsuite solve."""
    m = len(u_ref)
    C = np.array([r.A for r in rows])
    qp = proxsuite.proxqp.dense.QP(m, 0, len(rows), True)
    s = qp.settings
    s.eps_abs, s.eps_rel, s.verbose, s.max_iter = 1e-10, 0.0, False, 1000
    s.check_duality_gap, s.eps_duality_gap_abs, s.eps_duality_gap_rel = True, 1e-10, 0.0  # exact complementarity
    qp.init(np.eye(m), -u_ref, None, None, C, np.array([r.b for r in rows]), np.full(len(rows), np.inf), lo, hi)
    qp.solve()
    ok = qp.results.info.status == proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED
    return np.array(qp.results.x), ok


def instance(rng, m, k):
    lo, hi = -rng.uniform(0.5, 3.0, m), rng.uniform(0.5, 3.0, m)
    u_ref = rng.normal(0, 2.0, m)
    centre = rng.uniform(lo, hi) * 0.5  # every row is met at this inner point: the problem is feasible
    rows = []
    for _ in range(1 + k):
        A = rng.normal(size=m)
        rows.append(Row(A, float(A @ centre) - rng.uniform(0.0, 1.0), 0.1))
    return u_ref, rows, lo, hi


@pytest.mark.parametrize("m", [3, 4])
def test_hard_rows_match_plain_proxsuite_and_kkt(m):
    rng = np.random.default_rng(40 + m)
    qp = ConflictAwareQP(m, max_hard=K)
    for n in range(200):
        k = n % (K + 1)
        u_ref, rows, lo, hi = instance(rng, m, k)
        if n % 4 == 1 and k:
            rows[1] = Row(np.zeros(m), -math.inf, 0.4)  # a pair row with no authority: inactive
        res = qp.solve(u_ref, rows[0], lo, hi, hard=rows[1:])
        assert res.status == "ok", n
        active = [r for r in rows if math.isfinite(r.b)]
        ref, ok = plain_qp(u_ref, active, lo, hi)
        assert ok
        np.testing.assert_allclose(res.u, ref, atol=2e-6)  # unique: strictly convex
        assert (res.hard_residuals >= -1e-7).all() and res.safety_residual >= -1e-7
        # stationarity with every hard row's multiplier, complementarity of each
        stat = res.u - u_ref - res.mu_minus + res.mu_plus - res.lambda_s * rows[0].A
        for lam, r in zip(res.lambda_hard, rows[1:], strict=True):
            if math.isfinite(r.b):
                stat = stat - lam * r.A
                assert lam >= 0.0 and abs(lam * float(r.A @ res.u - r.b)) < 1e-6
            else:
                assert lam == 0.0
        assert float(np.abs(stat).max()) < 1e-6, n


def test_hard_rows_with_perception_rows_meet_kkt():
    """Each instance on a new QP: warm-started along this jumpy random sequence, proxsuite now and
    then stops with a stationarity error of ~1e-3 with the perception rows, hard rows or not (1 of
    300 here); the maths is checked on cold solves."""
    rng = np.random.default_rng(7)
    for n in range(100):
        qp = ConflictAwareQP(4, max_hard=K)
        u_ref, rows, lo, hi = instance(rng, 4, 1 + n % K)
        pi = Row(rng.normal(size=4), rng.normal(), 0.0)
        eta = Row(rng.normal(size=4), rng.normal(), 0.0)
        res = qp.solve(u_ref, rows[0], lo, hi, pi, eta, w_pi=2.0, w_eta=0.5, hard=rows[1:])
        assert res.status == "ok"
        out = kkt_residuals(res, u_ref, (rows[0], pi, eta), (2.0, 0.5), 2)
        stat = out.pop("stationarity_u")
        stat_u = res.u - u_ref - res.mu_minus + res.mu_plus - res.lambda_s * rows[0].A \
            - res.lambda_pi * pi.A - res.lambda_eta * eta.A
        for lam, r in zip(res.lambda_hard, rows[1:], strict=True):
            stat_u = stat_u - lam * r.A
        assert stat >= 0.0 and float(np.abs(stat_u).max()) < 1e-6
        assert max(out.values()) < 1e-6, out
        assert (res.hard_residuals >= -1e-7).all()


def test_conflicting_hard_rows_brake_and_too_many_rows_are_refused():
    qp = ConflictAwareQP(3, max_hard=2)
    lo, hi = np.full(3, -2.0), np.full(3, 2.0)
    brake = np.array([-1.0, 0.0, 0.0])
    res = qp.solve(np.zeros(3), Row(np.array([1.0, 0, 0]), 1.5, 0.1), lo, hi, brake=brake,
                   hard=[Row(np.array([-1.0, 0, 0]), 1.5, 0.1)])
    assert res.status == "safety_infeasible" and np.array_equal(res.u, brake)
    assert res.hard_residuals[0] == pytest.approx(1.0 - 1.5)
    # the same QP then solves a feasible problem (no warm start from the failed one)
    res = qp.solve(np.zeros(3), Row(np.array([1.0, 0, 0]), 0.5, 0.1), lo, hi, brake=brake,
                   hard=[Row(np.array([0.0, 1.0, 0]), 0.25, 0.1)])
    assert res.status == "ok"
    np.testing.assert_allclose(res.u, [0.5, 0.25, 0.0], atol=1e-7)
    with pytest.raises(ValueError, match="at most 2"):
        qp.solve(np.zeros(3), Row(np.zeros(3), -1.0, 0.1), lo, hi, hard=[Row(np.zeros(3), -1.0, 0.1)] * 3)
