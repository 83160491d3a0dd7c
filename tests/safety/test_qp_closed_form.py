"""The safety-row-alone QP in closed form (shared.safety.qp_closed.project_on_row_and_box, what
ConflictAwareQP.solve uses when no perception row is given) against proxsuite on the same
problem (closed_form=False) and against the KKT conditions, on random and degenerate instances."""

import numpy as np
import pytest

from shared.safety.cbf import Row
from shared.safety.qp import ConflictAwareQP
from shared.safety.qp_closed import project_on_row_and_box
from tests.safety.test_qp_filter import kkt_residuals


def _instance(rng, m):
    lo = -rng.uniform(0.2, 3.0, m)
    hi = rng.uniform(0.2, 3.0, m)
    u_ref = rng.normal(0, 2.0, m)  # inside and outside the box
    A = rng.normal(size=m)
    if rng.uniform() < 0.3:  # components with no effect on the row
        A[rng.integers(m)] = 0.0
    best = float(np.maximum(A * lo, A * hi).sum())
    kind = rng.integers(4)
    b = (best - rng.uniform(0.0, 2.0) if kind == 0 else  # attainable, often active
         best if kind == 1 else  # only the best box vertex (or face) meets it
         float(A @ np.clip(u_ref, lo, hi)) if kind == 2 else  # u_ref's clip exactly on the row
         float(A @ np.clip(u_ref, lo, hi)) - 1.0)  # inactive
    return u_ref, Row(A, b, 0.1), lo, hi, kind == 1


@pytest.mark.parametrize("m", [2, 3, 4])
def test_closed_form_matches_proxsuite_and_kkt(m):
    rng = np.random.default_rng(100 + m)
    fast, slow = ConflictAwareQP(m), ConflictAwareQP(m, closed_form=False)
    proxsuite_failed = 0
    for _ in range(400):
        u_ref, row, lo, hi, at_vertex = _instance(rng, m)
        a = fast.solve(u_ref, row, lo, hi)
        b = slow.solve(u_ref, row, lo, hi)
        assert a.status == "ok" and a.extra.get("closed_form")
        if b.status != "ok":  # proxsuite, warm-started along this jumpy sequence, may fail; its cold
            # re-solve (a new solver: init() on the used one failed on 26 of these 1200) must then solve
            # it, except where only a box vertex or face meets the row; the closed form is exact there
            assert at_vertex
            proxsuite_failed += 1
            b = a
        # the projection is unique (strictly convex): the inputs agree
        np.testing.assert_allclose(a.u, b.u, atol=2e-6)
        assert np.all(a.u >= lo - 1e-12) and np.all(a.u <= hi + 1e-12)
        assert a.safety_residual >= -1e-9 * max(1.0, abs(row.b))
        for name, r in kkt_residuals(a, u_ref, (row, None, None), (1.0, 1.0), 2).items():
            assert r < 1e-9 * max(1.0, abs(row.b), float(np.abs(u_ref).max())), (name, r)
        assert a.lambda_s >= 0 and np.all(a.mu_plus >= 0) and np.all(a.mu_minus >= 0)
        # complementarity of the box: a multiplier only where its bound is active
        assert np.all((a.mu_plus == 0) | np.isclose(a.u, hi)) and np.all((a.mu_minus == 0) | np.isclose(a.u, lo))
        free = (row.A != 0) & (a.u > lo + 1e-6) & (a.u < hi - 1e-6)
        if free.any():  # lambda is unique where a component the row moves is off its bounds
            # (else any lambda past the last knot is a multiplier: a vertex, degenerate)
            assert a.lambda_s == pytest.approx(b.lambda_s, rel=1e-4, abs=1e-5)
    assert proxsuite_failed < 20  # nearly every instance is compared with proxsuite


def test_known_answers():
    lo, hi = np.full(2, -2.0), np.full(2, 2.0)
    # the row pushes u_x up to 0.5 from 1.0 ... i.e. u_x <= 0.5: lambda = 0.5
    u, lam, mp, mm = project_on_row_and_box(np.array([1.0, 0.0]), np.array([-1.0, 0.0]), -0.5, lo, hi)
    np.testing.assert_allclose(u, [0.5, 0.0]) and np.testing.assert_allclose([lam], [0.5])
    # the row needs u_x + u_y >= 3.5 from u_ref = 0: u_y saturates at 2 on the way, u_x = 1.5
    u, lam, mp, mm = project_on_row_and_box(np.zeros(2), np.array([1.0, 2.0]), 5.5, lo, hi)
    np.testing.assert_allclose(u, [1.5, 2.0])
    assert lam == pytest.approx(1.5) and mp[1] == pytest.approx(1.0) and mp[0] == 0.0
    # inactive: u is u_ref clipped, the box multipliers are the clip's
    u, lam, mp, mm = project_on_row_and_box(np.array([5.0, -7.0]), np.array([0.0, 1.0]), -10.0, lo, hi)
    np.testing.assert_allclose(u, [2.0, -2.0]) and np.testing.assert_allclose(mp, [3.0, 0.0])
    np.testing.assert_allclose(mm, [0.0, 5.0])
    assert lam == 0.0


def test_perception_rows_still_go_to_proxsuite():
    qp = ConflictAwareQP(2)
    row = Row(np.array([1.0, 0.0]), -1.0, 0.1)
    res = qp.solve(np.zeros(2), row, np.full(2, -2.0), np.full(2, 2.0), Row(np.array([0.0, 1.0]), 0.5, 0.0))
    assert res.status == "ok" and not res.extra.get("closed_form") and res.iterations > 0


def test_a_nan_input_is_never_ok():
    """The closed form must not pass a NaN through as "ok" (proxsuite's path fails it): it brakes."""
    qp = ConflictAwareQP(3)
    lo, hi = np.full(3, -2.0), np.full(3, 2.0)
    brake = np.array([0.5, 0.0, 0.0])
    res = qp.solve(np.array([np.nan, 0.0, 0.0]), Row(np.array([1.0, 0.0, 0.0]), 0.5, 0.1), lo, hi, brake=brake)
    assert res.status == "solver_failed" and np.array_equal(res.u, brake)
    res = qp.solve(np.zeros(3), Row(np.array([np.nan, 1.0, 0.0]), 0.5, 0.1), lo, hi, brake=brake)
    assert res.status != "ok" and np.isfinite(res.u).all()
