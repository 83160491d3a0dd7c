"""The site safety service answers each robot's newest state, never a backlog.

It once answered every state in its Zenoh callback: at 8 robots x 50 Hz on a loaded machine it fell
1-8 s behind, so every term reached its controller too late and every command was a brake. Now the
callback only stores the newest state per robot and one worker answers them in arrival order. The
service runs in process here (a real ServiceNode on a real router carries what it publishes)."""

from __future__ import annotations

import contextlib
import threading

import numpy as np

from services.fleet_safety.service import FleetSafetyConfig, FleetSafetyService
from shared.maps.scenes import make_scene
from shared.params import Params
from shared.safety.barrier import SafetyBarrier
from shared.safety.spatial_index import SpatialIndex
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode
from tests.helpers_proc import router


def test_only_the_newest_state_of_each_robot_is_answered(tmp_path) -> None:
    with contextlib.ExitStack() as st:
        ep = st.enter_context(router(tmp_path, auth=False))
        node = st.enter_context(ServiceNode("fleet_safety", Keys("site", "splatpilot", "site"),
                                            zenoh_config(connect=[ep])))
        svc = FleetSafetyService(FleetSafetyConfig(robots=("r0", "r1"), connect=[ep]), node)
        P = Params()
        svc.barrier = SafetyBarrier.from_index(SpatialIndex(make_scene("tiny").map), P.eps, P.beta, P.r_v,
                                               P.barrier_tol)
        svc.map_version = 1
        answered: list[tuple[str, int, str | None]] = []
        publish = node.publish

        def recording_publish(key, kind, body, **kw):
            if kind == "safety.terms":
                answered.append((key.split("/")[1], body["stamp"], body["epoch"]))
            return publish(key, kind, body, **kw)

        node.publish = recording_publish  # type: ignore[method-assign]

        def state(robot: str, stamp: int, y: float) -> None:
            svc.on_state(robot, {"stamp": stamp, "seq": stamp, "epoch": f"run-{robot}", "t_wall": 0.0,
                                 "x": np.array([-1.5, y, 0.6, 0.0, 0.0, 0.0, 0.0])})

        for k in range(5):  # a burst while the worker is busy elsewhere: r0's 5 states, r1's 3
            state("r0", k, 0.0)
            if k < 3:
                state("r1", 100 + k, 1.0)
        assert svc.pending() == 2 and svc.superseded == 6
        stop = threading.Event()
        worker = threading.Thread(target=svc.answer_pending, args=(stop,), daemon=True)
        worker.start()
        try:
            for _ in range(200):
                if len(answered) >= 2:
                    break
                stop.wait(0.01)
            state("r1", 103, 1.0)  # a state after the burst is answered too
            for _ in range(200):
                if len(answered) >= 3:
                    break
                stop.wait(0.01)
        finally:
            stop.set()
            worker.join(2.0)
        # each superseding state goes to the back: r0's 4 came after r1's 102, so r1 is answered first
        assert answered == [("r1", 102, "run-r1"), ("r0", 4, "run-r0"), ("r1", 103, "run-r1")]
        assert svc.pending() == 0
