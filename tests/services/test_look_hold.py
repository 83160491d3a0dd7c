"""The controller's hold at a look's viewpoint and the simulator's aimed camera (issue 32), in
process: a plan.path `look` is checked field by field (a malformed one names the field and changes
nothing), the camera is aimed at the passage on the approach, the hold starts at the viewpoint,
brakes until the next route or its timeout (then it asks once), and ctrl.cmd's look_yaw turns the
simulator's camera only while it is sent."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.controller.look_hold import HOLD_SLACK_S, LookHold, parse_look
from services.simulator.config import SimulatorConfig
from services.simulator.simulation import Simulation
from shared.maps.scenes import make_scene

LOOK = {"viewpoint": [1.0, 2.0, 0.6], "yaw": 0.5, "n_looks": 3, "hold_s": 4.0}


@pytest.mark.parametrize("body, field", [
    ({"plan_kind": "sideways"}, "plan_kind"),
    ({"plan_kind": "look_then_pass", "look": [1, 2]}, "look"),
    ({"plan_kind": "look_then_pass", "look": {**LOOK, "viewpoint": [1.0, np.nan, 0.6]}}, "look.viewpoint"),
    ({"plan_kind": "look_then_pass", "look": {**LOOK, "viewpoint": [1.0, 2.0]}}, "look.viewpoint"),
    ({"plan_kind": "look_then_pass", "look": {**LOOK, "yaw": math.inf}}, "look.yaw"),
    ({"plan_kind": "look_then_pass", "look": {**LOOK, "n_looks": 2.5}}, "look.n_looks"),
    ({"plan_kind": "look_then_pass", "look": {**LOOK, "hold_s": 1e6}}, "look.hold_s"),
    ({"plan_kind": "fallback", "look": LOOK}, "look"),
])
def test_a_malformed_look_names_its_field(body, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        parse_look(body)


def test_the_hold_brakes_at_the_viewpoint_until_its_timeout_then_asks_once():
    kind, look = parse_look({"plan_kind": "look_then_pass", "look": LOOK})
    assert kind == "look_then_pass" and look is not None
    hold = LookHold()
    hold.followed("g1", 1, kind, look)
    vp = np.array(LOOK["viewpoint"])
    assert hold.step("g1", True, vp + [2.0, 0, 0], now=0.0) == (False, False)  # on the way
    assert hold.look_yaw is None
    assert hold.step("g1", True, vp + [1.0, 0, 0], now=0.0) == (False, False)  # on the approach: flies on,
    assert hold.look_yaw == 0.5  # the camera already at the passage (its views count)
    assert hold.step("g2", True, vp, now=0.0) == (False, False)  # another goal's
    assert hold.step("g1", True, vp + [0.2, 0, 0], now=10.0) == (True, False)  # arrived: hold
    assert hold.look_yaw == 0.5
    assert hold.step("g1", True, vp + [0.5, 0, 0], now=12.0) == (True, False)  # holds once arrived
    assert hold.step("g1", True, vp, now=10.0 + LOOK["hold_s"] + HOLD_SLACK_S + 0.1) == (False, True)  # timed out
    assert hold.step("g1", True, vp, now=30.0) == (False, False) and hold.expired == 1  # asked once only
    hold.followed("g1", 2, "direct", None)  # a new route without a look ends any hold
    assert hold.order is None and hold.plan_kind == "direct"


def test_look_yaw_turns_the_simulators_camera_only_while_sent():
    tiny = make_scene("tiny").map
    sim = Simulation(SimulatorConfig(model="double_integrator", heading=math.pi), tiny)
    assert sim.camera_pose()[3] == pytest.approx(math.pi)
    assert sim.set_command({"stamp": 0, "u": [0.0, 0.0, 0.0], "status": "ok", "look_yaw": 0.5})
    assert sim.camera_pose()[3] == pytest.approx(0.5)
    for bad in (math.nan, "west", True, None):  # no valid look_yaw: the heading again
        assert sim.set_command({"stamp": 0, "u": [0.0, 0.0, 0.0], "status": "ok", "look_yaw": bad})
        assert sim.camera_pose()[3] == pytest.approx(math.pi)
