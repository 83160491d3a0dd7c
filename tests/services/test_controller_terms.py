"""The controller matches each state with its own safety terms, across a simulator restart.

A restarted simulator (a new `epoch`) numbers its states from 0 again. The controller once kept
terms by stamp alone and, when it held too many, dropped the smallest stamps: after a restart those
were the new run's, so the terms a tick was waiting for were thrown away every 33 states and the
tick braked for want of them (found by the chaos soak: 4 ticks without a command every 0.66 s until
the controller itself restarted). These tests drive the controller's own handlers in process (a real
ServiceNode on a real router carries what it publishes).
"""

import contextlib
import itertools
import math

import numpy as np
import pytest

from services.controller.service import TERMS_KEPT, ControllerConfig, ControllerService
from shared.maps.scenes import make_scene
from shared.params import Params
from shared.safety.barrier import SafetyBarrier
from shared.safety.cbf import safety_row
from shared.safety.dynamics import make_model
from shared.safety.spatial_index import SpatialIndex
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode
from tests.helpers_proc import router

KEYS = Keys("r0")


@pytest.fixture
def controller(tmp_path):
    m = make_scene("tiny").map
    P = Params()
    barrier = SafetyBarrier.from_index(SpatialIndex(m), P.eps, P.beta, P.r_v, P.barrier_tol)
    model = make_model("unicycle", height=0.5)
    x = np.array([-0.6, -0.75, math.pi / 2])
    bv = barrier.evaluate(model.position(x))
    row, psi1 = safety_row(model, x, bv, P)
    assert bv.h > 0
    with contextlib.ExitStack() as st:
        ep = st.enter_context(router(tmp_path))
        node = st.enter_context(ServiceNode("controller", KEYS, zenoh_config(connect=[ep])))
        svc = ControllerService(ControllerConfig(connect=[ep], model="unicycle"), node)
        svc.on_params({"version": 1, "params": {"safety_max_age_s": 0.02}})  # a missing term costs 20 ms
        statuses: list[tuple[str | None, int, str]] = []
        publish = node.publish

        def recording_publish(key, kind, body, **kw):
            if kind == "ctrl.cmd":
                statuses.append((svc._state.get("epoch") if svc._state else None, body["stamp"], body["status"]))
            return publish(key, kind, body, **kw)

        node.publish = recording_publish  # type: ignore[method-assign]
        t = itertools.count()

        def step(epoch: str, stamp: int, terms_epoch: str | None) -> str:
            """One state of run `epoch`; its terms (tagged `terms_epoch`; None: not sent) first."""
            if terms_epoch is not None:
                svc.on_terms({"stamp": stamp, "epoch": terms_epoch, "map_version": 1, "h": bv.h,
                              "row_A": row.A, "row_b": row.b, "psi1": psi1, "rho_min": bv.rho_min,
                              "compute_ms": 0.1})
            svc.on_state({"stamp": stamp, "seq": stamp, "epoch": epoch, "x": x, "t": 0.02 * next(t)})
            assert svc.tick(timeout=1.0)
            assert statuses[-1][:2] == (epoch, stamp)
            return statuses[-1][2]

        yield step


def test_terms_survive_a_simulator_restart(controller):
    step = controller
    for k in range(1000, 1000 + 2 * TERMS_KEPT):  # a long first run: large stamps
        assert step("run-a", k, "run-a") == "ok"
    got = [step("run-b", k, "run-b") for k in range(4 * TERMS_KEPT)]  # the restart: stamps from 0
    assert got == ["ok"] * len(got)  # every tick found its own terms (no brake_no_safety)


def test_terms_of_the_run_before_are_never_used(controller):
    step = controller
    for k in range(TERMS_KEPT // 2):  # a short first run, then a restart: the stamps overlap
        assert step("run-a", k, "run-a") == "ok"
    # the new run's states get no terms of their own: the old run's terms for the same stamps are
    # there, and must not be taken for them (they describe another state)
    assert [step("run-b", k, None) for k in range(8)] == ["brake_no_safety"] * 8
    assert [step("run-b", k, "run-b") for k in range(8, 16)] == ["ok"] * 8
