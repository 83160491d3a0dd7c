"""Safety and controller in one process: the loop's optional fused variant (docs/design/loop.md).

    python -m services.fused --connect tcp/127.0.0.1:7447 --model double_integrator --state-dir DIR

The same two cores as the separate services, services.safety.service.SafetyService and
services.controller.service.ControllerService, on one Zenoh session. What changes is only
how a state becomes a command: in the separate graph a sim.state crosses the bus to the
safety service, its safety.terms cross the bus to the controller, whose tick thread wakes
for the state and again for the terms. Here the controller's tick thread wakes once, for
the newest state (older ones are skipped, as in the controller), computes that state's
terms itself (SafetyService.terms_body: the same function, the same map version), solves
the QP and puts the command on the bus: one message in, one out, one wake-up. The terms
are still published (after the command) for operators and the recorder. (Doing the work
in the subscriber's callback instead would queue states behind a slow tick.)

The identity `fused` may do what `safety` and `controller` may (shared.wire.acl). The graph
runs it instead of those two with `--set loop=fused` (deploy/graph.toml, `when`).
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from services.common import check_positive, follow_params, get_params, settle_heap
from services.controller.service import ControllerConfig, ControllerService
from services.safety.service import SafetyConfig, SafetyService
from shared.params import Params
from shared.safety.barrier import SafetyBarrier
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode, retry_until_ready, stop_on_signals

log = logging.getLogger("splatpilot.fused")
SERVICE_NAME = "fused"


@dataclass(frozen=True)
class FusedConfig:
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    map_timeout_s: float = 60.0

    def __post_init__(self) -> None:
        check_positive(self, "map_timeout_s")


class FusedLoop:
    """The controller's tick with the safety core in line: controller.terms_of computes each
    state's terms on the tick's own thread (the same function and map version as the safety
    service); the terms go on the bus after the command."""

    def __init__(self, config: FusedConfig, node: ServiceNode) -> None:
        c = config.controller
        self.node = node
        self.controller = ControllerService(c, node)
        self.safety = SafetyService(SafetyConfig(connect=c.connect, robot=c.robot, model=c.model, height=c.height,
                                                 map_timeout_s=config.map_timeout_s), node)
        self.controller.terms_of = self._terms_of
        self.controller.barrier_of = self._barrier_of  # the shield uses the safety core's map version
        self._pending: dict[str, Any] | None = None
        self.safety_errors = 0

    def warm_up(self) -> None:
        """One state's terms before announcing: the first call compiles the barrier's kernels (numba),
        seconds on a busy machine, which must not stall the tick thread (the supervisor would
        see a state arriving and no command; the separate safety service meanwhile lets the
        controller brake). SafetyService.load_map warmed the barrier's own kernels (warm_up)."""
        t0 = time.perf_counter()
        x = self.safety.model.state_from(np.zeros(3), 0.0)
        self.safety.terms_body({"stamp": 0, "x": np.asarray(x, dtype=np.float64)})
        log.info("fused: safety core warm in %.2f s", time.perf_counter() - t0)

    def _barrier_of(self, version: int, params: Params) -> SafetyBarrier | None:
        cur = self.safety.current  # the terms' own: the same tick thread computed them from it
        return cur.barrier if cur is not None and cur.version == version else None

    def _terms_of(self, state: dict) -> dict | None:
        try:
            terms = self.safety.terms_body(state)
        except ValueError as e:  # a state the safety core refuses: no terms, so the tick brakes
            self.safety_errors += 1
            if self.safety_errors <= 3 or self.safety_errors % 100 == 0:
                log.warning("fused: no safety terms for a state (%d so far): %s", self.safety_errors, e)
            return None
        self._pending = terms
        return terms

    def tick(self, timeout: float = 0.1) -> bool:
        ticked = self.controller.tick(timeout)
        terms, self._pending = self._pending, None
        if terms is not None:  # for operators and the recorder, after the command
            self.node.publish(self.node.keys.safety_terms, "safety.terms", terms)
            self.safety.answered += 1
        return ticked


def main(config: FusedConfig, stop: threading.Event | None = None) -> int:
    stop = stop_on_signals(stop)
    c = config.controller
    with ServiceNode(SERVICE_NAME, Keys(c.robot), zenoh_config(connect=c.connect)) as node:
        loop = FusedLoop(config, node)
        params = get_params(node)
        retry_until_ready(loop.safety.load_map, config.map_timeout_s, stop, "the map store", log)
        loop.warm_up()

        def on_params(body: dict) -> None:
            loop.safety.on_params(body)
            loop.controller.on_params(body)

        follow_params(node, on_params, params)
        loop.safety.apply_params()  # the initial set before the announce (the loader applies the ones after)
        ctl = loop.controller
        node.subscribe(node.keys.map_version, "map.version", loop.safety.on_map_version)
        node.subscribe(node.keys.sim_state, "sim.state", ctl.on_state)
        node.subscribe(node.keys.eig_directions, "eig.directions", ctl.on_directions)
        node.subscribe(node.keys.sim_collision, "sim.collision", ctl.on_collision)
        node.subscribe(node.keys.plan_path, "plan.path", ctl.on_plan)
        node.queryable(node.keys.safety_risk, loop.safety.on_risk_query, kind="safety.risk_query",
                       reply_kind="safety.risk")
        node.queryable(node.keys.ctrl_goal, ctl.on_goal, kind="ctrl.goal")
        loader = threading.Thread(target=loop.safety.map_loader, args=(stop,), daemon=True)
        loader.start()
        settle_heap()  # the loop's GC passes scan only what the loop allocates
        node.announce()
        print(f"fused: ready (map version {loop.safety.current.version if loop.safety.current else None})",
              flush=True)
        ctl.resume_goal()
        next_status = time.monotonic() + c.status_every_s
        while not stop.is_set():
            loop.tick(timeout=0.1)
            if time.monotonic() >= next_status:
                next_status = time.monotonic() + c.status_every_s
                ctl.send_goal_status()
        ctl.flush_goal()  # the last status on disk before the process goes
    return 0
