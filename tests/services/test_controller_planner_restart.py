"""A goal outlives a restart of the planner it needs (found by the chaos soak: goals posted while a
killed planner restarted were aborted within 0.5 s, "no planner answered": lost goals).

The controller runs in process on a real router with planner = "required"; the planner is a real
ServiceNode queryable that comes up late (or never), as a restarted planner does.
"""

import contextlib
import threading
import time

from services.controller.service import ControllerConfig, ControllerService
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode
from tests.helpers_proc import router

KEYS = Keys("r0")
PLAN_TIMEOUT_S = 3.0


def _goal_with_planner_after(tmp_path, planner_after_s: float | None) -> tuple[dict, float, int]:
    """Post a goal with no planner up; one comes up after `planner_after_s` (None: never) and
    answers that it cannot plan (an error reply, as the planner's). Returns (the goal's reply,
    seconds it took, planner requests)."""
    asked = [0]

    def plan(body: dict) -> dict:
        asked[0] += 1
        raise RuntimeError("no route (test planner)")

    with contextlib.ExitStack() as st:
        ep = st.enter_context(router(tmp_path))
        node = st.enter_context(ServiceNode("controller", KEYS, zenoh_config(connect=[ep])))
        svc = ControllerService(ControllerConfig(connect=[ep], model="double_integrator", planner="required",
                                                 plan_timeout_s=PLAN_TIMEOUT_S), node)
        node.queryable(KEYS.ctrl_goal, svc.on_goal, kind="ctrl.goal")
        if planner_after_s is not None:
            def late_planner() -> None:
                time.sleep(planner_after_s)
                p = st.enter_context(ServiceNode("planner", KEYS, zenoh_config(connect=[ep])))
                p.queryable(KEYS.plan_request, plan, kind="plan.request", reply_kind="plan.path")
            threading.Thread(target=late_planner, daemon=True).start()
        t0 = time.monotonic()
        reply = svc.on_goal({"op": "set", "id": "g1", "position": [1.0, 0.0, 0.5], "tolerance": 0.2})
        return reply, time.monotonic() - t0, asked[0]


def test_a_goal_waits_for_a_restarting_planner(tmp_path):
    reply, took, asked = _goal_with_planner_after(tmp_path, 1.0)
    assert asked == 1  # the planner that came up was asked, once
    assert reply["status"] == "unreachable" and "no route (test planner)" in reply["reason"], reply
    assert 1.0 <= took < PLAN_TIMEOUT_S, took


def test_a_goal_is_aborted_when_no_planner_comes(tmp_path):
    reply, took, _ = _goal_with_planner_after(tmp_path, None)
    assert reply["status"] == "aborted" and "no planner answered" in reply["reason"], reply
    assert took >= PLAN_TIMEOUT_S - 0.1, took  # it waited the whole plan_timeout_s, not 0.5 s
