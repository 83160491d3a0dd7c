"""The filter's second solve on floats (shared.safety.qp_hard, ConflictAwareQP._hard_rows_floats): the
safety row and further hard rows, the first answer (the safety row alone) as the guess, as filter_input
asks for it. Against an independent proxsuite solve of the plain problem and qp_exact's answer, and the
KKT conditions (stationarity with every multiplier, complementarity, feasibility); the float path answers
most such solves and hands the rest to qp_exact; a pair of rows that cannot be met brakes as before; a
NaN or inf anywhere never takes the float path. On the code before it, no answer carries extra["floats"].
"""

import math

import numpy as np
import pytest

from shared.safety.cbf import Row
from shared.safety.qp import ConflictAwareQP
from shared.safety.qp_closed import guess_modes
from shared.safety.qp_exact import STRICT, TOL, SmallQP, _try_one, scale_of, solve_exact, violation
from shared.safety.qp_hard import try_hard_mode
from tests.safety.test_qp_hard_rows import instance, plain_qp

K = 6


def _second_solve(qp: ConflictAwareQP, u_ref, rows, lo, hi):
    """filter_input's two solves: the safety row alone, then every row with its answer as the guess."""
    first = qp.solve(u_ref, rows[0], lo, hi)
    return first, qp.solve(u_ref, rows[0], lo, hi, hard=rows[1:], guess=first.u)


def _check_kkt(res, u_ref, rows, lo, hi, tol=1e-7):
    stat = res.u - u_ref - res.mu_minus + res.mu_plus - res.lambda_s * rows[0].A
    assert res.lambda_s >= 0.0 and abs(res.lambda_s * float(rows[0].A @ res.u - rows[0].b)) < tol
    for lam, r in zip(res.lambda_hard, rows[1:], strict=True):
        stat = stat - lam * r.A
        assert lam >= 0.0 and abs(lam * float(r.A @ res.u - r.b)) < tol
        assert float(r.A @ res.u) >= r.b - tol
    assert float(np.abs(stat).max()) < tol
    assert (res.u >= lo).all() and (res.u <= hi).all()
    assert float(np.abs(res.mu_plus * (hi - res.u)).max()) < tol
    assert float(np.abs(res.mu_minus * (res.u - lo)).max()) < tol
    assert (res.mu_plus >= 0.0).all() and (res.mu_minus >= 0.0).all()


@pytest.mark.parametrize("m", [2, 3, 4])
def test_second_solves_match_the_references_and_kkt(m):
    rng = np.random.default_rng(70 + m)
    n_floats = n_second = 0
    for n in range(300):
        qp = ConflictAwareQP(m, max_hard=K)  # no last mode: the guess's modes alone
        u_ref, rows, lo, hi = instance(rng, m, 1 + n % K)
        first, res = _second_solve(qp, u_ref, rows, lo, hi)
        assert res.status == "ok", n
        ref, ok = plain_qp(u_ref, rows, lo, hi)
        assert ok
        np.testing.assert_allclose(res.u, ref, atol=2e-6)
        p = SmallQP(r=u_ref, G=np.array([r.A for r in rows]), h=np.array([r.b for r in rows]), S=np.zeros((0, m)),
                    s=np.zeros(0), w=np.zeros(0), q=(), lo=lo, hi=hi)
        exact = solve_exact(p)
        assert exact is not None
        np.testing.assert_allclose(res.u, exact.u, atol=1e-9 * max(1.0, float(np.abs(exact.u).max())))
        _check_kkt(res, u_ref, rows, lo, hi)
        if all(float(r.A @ first.u) >= r.b - 1e-7 * max(1.0, abs(r.b)) for r in rows[1:]):
            continue  # filter_input asks no second solve then
        n_second += 1
        n_floats += bool(res.extra.get("floats"))
        # the float path answers exactly where qp_exact's own test of the same guesses does
        sc = scale_of(p)
        verified = False
        for eq, pattern in guess_modes(p, first.u):
            one = _try_one(p, eq, pattern, TOL * sc) if len(eq) <= m else None
            if one is not None and violation(p, one[0]) <= STRICT * sc:
                verified = True
                break
        assert bool(res.extra.get("floats")) == verified, n
    assert n_second >= 100 and n_floats >= 0.3 * n_second, (n_floats, n_second)


def test_an_unverified_mode_is_not_an_answer():
    """A mode whose point breaks a row or has a negative multiplier is refused (qp_exact decides then)."""
    r, lo, hi = [2.0, 0.0], [-1.0, -1.0], [1.0, 1.0]
    G, h = [[1.0, 0.0]], [0.5]  # u_0 >= 0.5: at the optimum u_0 = 1 (hi), the row inactive
    assert try_hard_mode(r, G, h, lo, hi, (4,), 1e-10) is None  # the row active: lambda < 0
    assert try_hard_mode(r, G, h, lo, hi, (), 1e-10) is None  # none active: u_0 = 2 > hi
    u, lam = try_hard_mode(r, G, h, lo, hi, (2,), 1e-10)  # hi_0 active
    assert u == [1.0, 0.0] and lam == [1.0]
    assert try_hard_mode(r, G, h, lo, hi, (0, 2), 1e-10) is None  # lo_0 and hi_0 together


def test_rows_that_cannot_be_met_together_brake():
    qp = ConflictAwareQP(3, max_hard=K)
    lo, hi = -np.ones(3), np.ones(3)
    safety = Row(np.array([1.0, 0.0, 0.0]), 0.5, 0.1)
    against = Row(np.array([-1.0, 0.0, 0.0]), 0.2, 0.1)  # u_0 <= -0.2 and u_0 >= 0.5
    first = qp.solve(np.zeros(3), safety, lo, hi)
    res = qp.solve(np.zeros(3), safety, lo, hi, hard=[against], guess=first.u)
    assert res.status == "safety_infeasible" and not res.extra.get("floats")


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_a_non_finite_input_never_takes_the_float_path(bad):
    qp = ConflictAwareQP(3, max_hard=K)
    lo, hi = -np.ones(3), np.ones(3)
    safety = Row(np.array([1.0, 0.0, 0.0]), 0.5, 0.1)
    other = Row(np.array([0.0, 1.0, 0.0]), 0.3, 0.1)
    first = qp.solve(np.zeros(3), safety, lo, hi)
    guess = first.u.copy()
    guess[2] = bad
    res = qp.solve(np.zeros(3), safety, lo, hi, hard=[other], guess=guess)
    assert not res.extra.get("floats")
    assert res.status == "ok" and res.u[0] >= 0.5 - 1e-9 and res.u[1] >= 0.3 - 1e-9
