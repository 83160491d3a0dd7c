"""The safety forms (shared.safety.cbf.SAFETY_FORM_TABLE): one table, the same names as the
parameter's choices, and each form's terms carry the row its `row` gives from h_s at the robot."""

import math

import numpy as np
import pytest

from shared.params import SAFETY_FORMS, SPEC_BY_NAME, Params
from shared.safety.barrier import BruteForceBarrier
from shared.safety.cbf import SAFETY_FORM_TABLE, safety_form, safety_row, safety_terms
from shared.safety.dynamics import make_model
from tests.builders import wall_map


def test_the_table_is_the_parameter_choices() -> None:
    assert tuple(SAFETY_FORM_TABLE) == SAFETY_FORMS == SPEC_BY_NAME["safety_form"].choices
    assert all(f.name == name for name, f in SAFETY_FORM_TABLE.items())
    with pytest.raises(ValueError, match="safety_form"):
        safety_form("nope")


@pytest.mark.parametrize("form", SAFETY_FORMS)
@pytest.mark.parametrize("name", ["double_integrator", "drone", "unicycle"])
def test_each_form_gives_its_row(form: str, name: str) -> None:
    bar = BruteForceBarrier(wall_map(600, 1), eps=0.75, beta=50.0, r_v=0.15)
    prm = Params().updated(safety_form=form)
    model = make_model(name)
    rng = np.random.default_rng(5)
    for _ in range(40):
        x = model.state_from(np.array([rng.uniform(0.1, 0.8), rng.uniform(0.4, 1.4), rng.uniform(0.1, 1.0)]),
                             heading=float(rng.uniform(-3, 3)))
        if model.position_relative_degree == 2:
            x[3:6] = rng.normal(0.0, 0.7, 3)
        bv = bar.evaluate(model.position(x))
        terms = safety_terms(model, x, bar, prm, bv)
        row, psi1 = safety_row(model, x, bv, prm)
        if model.position_relative_degree == 1:
            assert terms.mode == "first_order"
        elif form != "backup":
            assert terms.mode == form and math.isnan(terms.h_bk) and terms.n_samples == 0
        if model.position_relative_degree == 1 or form != "backup" or terms.mode != "backup":
            # the row from h_s at the robot: every form but backup's own segment row
            np.testing.assert_array_equal(terms.row.A, row.A)
            assert terms.row.b == row.b and terms.psi1 == psi1
