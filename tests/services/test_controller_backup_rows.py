"""The backup set's further rows reach the controller's QP (issue 29).

The safety service computes a row at every low minimum of h_s along the stopping segment and at
its end (shared.safety.cbf.backup_row: SafetyTerms.extra). They travel in safety.terms as
extra_A / extra_b / extra_h and the controller solves with them as hard rows; malformed ones make
it brake. The controller's own handlers are driven in process, a real ServiceNode on a real router
carrying what it publishes (as tests/services/test_controller_terms.py).
"""

import contextlib
import itertools

import numpy as np
import pytest

from services.controller.service import ControllerConfig, ControllerService
from shared.safety.cbf import MAX_BACKUP_ROWS, Row
from shared.safety.filter import backup_rows_body, backup_rows_from_body
from shared.wire.codec import decode, encode
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode
from tests.helpers_proc import router

KEYS = Keys("r0")


@pytest.fixture
def controller(tmp_path):
    with contextlib.ExitStack() as st:
        ep = st.enter_context(router(tmp_path))
        node = st.enter_context(ServiceNode("controller", KEYS, zenoh_config(connect=[ep])))
        svc = ControllerService(ControllerConfig(connect=[ep], model="double_integrator"), node)
        svc.on_params({"version": 1, "params": {"safety_max_age_s": 0.05}})
        cmds: list[dict] = []
        publish = node.publish

        def recording_publish(key, kind, body, **kw):
            if kind == "ctrl.cmd":
                cmds.append(body)
            return publish(key, kind, body, **kw)

        node.publish = recording_publish  # type: ignore[method-assign]
        stamps = itertools.count()

        def step(extra: dict) -> dict:
            """One state at rest at the origin; its terms: an inactive primary row plus `extra`."""
            k = next(stamps)
            svc.on_terms({"stamp": k, "epoch": "e", "map_version": 1, "h": 0.5, "row_A": np.zeros(3),
                          "row_b": -10.0, "psi1": 0.5, "rho_min": 0.5, "compute_ms": 0.1, **extra})
            svc.on_state({"stamp": k, "seq": k, "epoch": "e", "x": np.zeros(6), "t": 0.02 * k})
            assert svc.tick(timeout=1.0)
            assert cmds[-1]["stamp"] == k
            return cmds[-1]

        yield step


def test_the_further_rows_bind_in_the_controllers_qp(controller):
    # a further row asking for u_x >= 1 (the nominal at rest without a goal asks for ~0)
    row = Row(np.array([1.0, 0.0, 0.0]), 1.0, 0.02)
    cmd = controller(backup_rows_body([row], 3))
    assert cmd["status"] == "ok"
    assert cmd["u"][0] >= 1.0 - 1e-7, cmd["u"]
    # without further rows the same state is answered near rest
    cmd = controller(backup_rows_body([], 3))
    assert cmd["status"] == "ok" and abs(cmd["u"][0]) < 0.5


@pytest.mark.parametrize("bad", [
    {"extra_A": np.ones((1, 2)), "extra_b": np.array([0.0]), "extra_h": np.array([0.0])},  # wrong m
    {"extra_A": np.ones((1, 3)), "extra_b": np.array([np.inf]), "extra_h": np.array([0.0])},  # +inf b
    {"extra_A": np.ones((1, 3)), "extra_b": np.array([np.nan]), "extra_h": np.array([0.0])},  # NaN b
    {"extra_A": np.full((1, 3), np.nan), "extra_b": np.array([0.0]), "extra_h": np.array([0.0])},
    {"extra_A": np.ones((2, 3)), "extra_b": np.array([0.0]), "extra_h": np.array([0.0])},  # counts differ
    {"extra_A": np.ones((0, 2)), "extra_b": np.zeros(0), "extra_h": np.zeros(0)},  # no rows, but of the wrong m
    {"extra_A": np.ones((0, 3)), "extra_b": np.zeros(0), "extra_h": np.zeros(1)},  # no rows, one h
    {"extra_A": np.ones((MAX_BACKUP_ROWS + 1, 3)), "extra_b": np.zeros(MAX_BACKUP_ROWS + 1),
     "extra_h": np.zeros(MAX_BACKUP_ROWS + 1)},  # more than the QP has room for
    {"extra_A": "rows", "extra_b": np.array([0.0])},
    {"extra_b": np.array([0.0])},  # half of them
])
def test_malformed_further_rows_brake(controller, bad):
    assert controller(bad)["status"] == "brake_bad_terms"


def test_rows_round_trip_the_wire():
    rows = [Row(np.array([0.1, -0.2, 0.3]), -0.5, 0.01), Row(np.array([1.0, 0.0, 0.0]), -np.inf, 0.2)]
    body = decode(encode("safety.terms", {"stamp": 1, "map_version": 1, **backup_rows_body(rows, 3)}))
    got = backup_rows_from_body(body, 3)
    assert got is not None and len(got) == 2
    for a, b in zip(rows, got):
        np.testing.assert_array_equal(a.A, b.A)
        assert a.b == b.b and a.h == b.h
    assert backup_rows_from_body({}, 3) == []
