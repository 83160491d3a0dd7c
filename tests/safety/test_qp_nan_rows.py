"""A safety row with a NaN in it never gives "ok" (found in review): before, the closed form read
b = NaN as met (NaN comparisons are False) and returned clip(u_ref) with status "ok", and a NaN in
A gave the box vertex of the lower bounds. Now such a row reads as infeasible: the QP returns the
model's brake (or, at rest, the box vertex along A where A can be trusted, and 0 where it cannot)."""

import math

import numpy as np
import pytest

from shared.safety.cbf import Row
from shared.safety.qp import ConflictAwareQP
from shared.safety.qp_closed import best_safety_input

LO, HI = np.full(3, -2.0), np.full(3, 2.0)
U_REF = np.array([1.5, -0.5, 0.25])
BRAKE = np.array([-1.0, 0.5, 0.0])


@pytest.mark.parametrize("closed_form", [True, False])
@pytest.mark.parametrize("row", [Row(np.array([1.0, 0.0, 0.0]), math.nan, math.nan),
                                 Row(np.array([math.nan, 1.0, 0.0]), 0.1, 0.0),
                                 Row(np.array([math.nan, math.nan, math.nan]), math.nan, math.nan)],
                         ids=["nan_b", "nan_A", "all_nan"])
def test_a_nan_safety_row_brakes(row: Row, closed_form: bool) -> None:
    qp = ConflictAwareQP(3, closed_form=closed_form)
    res = qp.solve(U_REF, row, LO, HI, brake=BRAKE)
    assert res.status != "ok"
    np.testing.assert_array_equal(res.u, BRAKE)
    # at rest (no brake input): the box vertex along the finite part of A (the filter's fail-safe there), 0 elsewhere
    at_rest = ConflictAwareQP(3, closed_form=closed_form).solve(U_REF, row, LO, HI)
    assert at_rest.status != "ok" and np.isfinite(at_rest.u).all()
    a = np.asarray(row.A)
    want = np.where(np.isnan(a).any(), 0.0, np.where(a > 0, HI, np.where(a < 0, LO, 0.0)))
    np.testing.assert_array_equal(at_rest.u, want)


def test_a_row_that_cannot_bind_is_still_met() -> None:
    """b = -inf (a row that cannot bind) is not a broken row: the answer is u_ref, "ok"."""
    res = ConflictAwareQP(3).solve(U_REF, Row(np.array([1.0, 0.0, 0.0]), -math.inf, 1.0), LO, HI, brake=BRAKE)
    assert res.status == "ok"
    np.testing.assert_allclose(res.u, U_REF)


def test_best_safety_input_trusts_no_nan_direction() -> None:
    fallback = np.array([0.3, -0.2, 0.1])
    np.testing.assert_array_equal(best_safety_input(np.array([math.nan, 1.0, -1.0]), LO, HI, fallback), fallback)
    np.testing.assert_array_equal(best_safety_input(np.array([2.0, 0.0, -1.0]), LO, HI, fallback),
                                  np.array([2.0, -0.2, -2.0]))  # unchanged where A is finite
