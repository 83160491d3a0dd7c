"""The QP controller: nominal controller + conflict-aware CBF-QP on every robot state.

    python -m services.controller --connect tcp/127.0.0.1:7447 --model double_integrator

For each `sim.state` it waits (at most `safety_max_age_s`) for the `safety.terms` of
that very state stamp, adds the perception rows when fresh `eig.directions` exist, solves
the QP and publishes `ctrl.cmd` and `ctrl.telemetry`. Watchdog: no safety terms for the
state in time -> brake at a_max (never the unfiltered nominal input); directions missing
or older than `perception_max_age_s` -> perception rows dropped, safety kept.
Goals arrive as `ctrl.goal` queries (from the gateway); their status is published on
`ctrl.goal_status`: active -> reached | aborted (collision, stalled) | canceled.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from services.common import follow_params, get_params
from shared.params import Params
from shared.safety.cbf import Directions, Row
from shared.safety.dynamics import make_model
from shared.safety.filter import filter_input
from shared.safety.nominal import nominal_input
from shared.safety.qp import ConflictAwareQP
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode, stop_on_signals

log = logging.getLogger("splatpilot.controller")


@dataclass(frozen=True)
class ControllerConfig:
    connect: list[str] = field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    robot: str = "r0"
    model: str = "double_integrator"
    height: float = 0.5
    stall_s: float = 30.0  # abort a goal whose best distance has not improved by 5 cm for this long
    reached_speed: float = 0.1  # double integrator: also slower than this to count as reached [m/s]


@dataclass
class Goal:
    id: str
    position: np.ndarray
    heading: float | None
    tolerance: float
    status: str = "active"
    reason: str = ""
    best_dist: float = math.inf
    t_best: float = field(default_factory=time.monotonic)


class ControllerService:
    def __init__(self, config: ControllerConfig, node: ServiceNode) -> None:
        self.config = config
        self.node = node
        self.keys = node.keys
        self.model = make_model(config.model, height=config.height)
        self.qp = ConflictAwareQP(self.model.m)
        self.params = Params()
        self.params_version = 0
        self.goal: Goal | None = None
        self._cv = threading.Condition()
        self._state: dict | None = None  # latest state body (+ "_t_recv")
        self._state_seen = -1
        self._terms: dict[int, dict] = {}
        self._directions: tuple[dict, float] | None = None
        self.counters = {"ticks": 0, "brakes": 0, "skipped_states": 0, "perception_used": 0}

    # -- inputs (Zenoh threads) -----------------------------------------------------------
    def on_state(self, body: dict) -> None:
        body["_t_recv"] = time.monotonic()
        with self._cv:
            if self._state is not None and self._state["stamp"] != self._state_seen:
                self.counters["skipped_states"] += 1
            self._state = body
            self._cv.notify_all()

    def on_terms(self, body: dict) -> None:
        with self._cv:
            self._terms[int(body["stamp"])] = body
            if len(self._terms) > 64:
                for k in sorted(self._terms)[:-32]:
                    del self._terms[k]
            self._cv.notify_all()

    def on_directions(self, body: dict) -> None:
        self._directions = (body, time.monotonic())

    def on_params(self, body: dict) -> None:
        if int(body["version"]) == self.params_version:
            return
        try:
            self.params = Params().updated(**dict(body["params"]))
            self.params_version = int(body["version"])
        except (ValueError, TypeError) as e:
            log.warning("controller: ignored params version %s: %s", body.get("version"), e)

    def on_collision(self, body: dict) -> None:
        g = self.goal
        if g is not None and g.status == "active":
            self._finish(g, "aborted", f"collision at {np.round(np.asarray(body['position']), 3).tolist()}")

    def on_goal(self, body: dict) -> dict:
        op = body.get("op")
        gid = str(body.get("id"))
        if op == "set":
            pos = np.asarray(body.get("position"), dtype=np.float64)
            if pos.shape != (3,) or not np.isfinite(pos).all():
                raise ValueError(f"position: expected 3 finite numbers, got {body.get('position')!r}")
            tol = float(body.get("tolerance") or 0.2)
            if not (math.isfinite(tol) and tol > 0):
                raise ValueError(f"tolerance: expected a positive number, got {tol}")
            heading = body.get("heading")
            if heading is not None and not math.isfinite(float(heading)):
                raise ValueError("heading: expected a finite number")
            old = self.goal
            if old is not None and old.status == "active":
                self._finish(old, "canceled", "replaced by a new goal")
            if self.model.name == "unicycle":
                pos[2] = self.model.height
            self.goal = Goal(gid, pos, None if heading is None else float(heading), tol)
            self._publish_goal(self.goal)
            return {"id": gid, "status": "active"}
        if op == "cancel":
            g = self.goal
            if g is None or g.id != gid:
                raise ValueError(f"id: no goal {gid!r}")
            if g.status == "active":
                self._finish(g, "canceled", "canceled by request")
            return {"id": gid, "status": g.status}
        raise ValueError(f"op: expected 'set' or 'cancel', got {op!r}")

    # -- goal bookkeeping -----------------------------------------------------------------
    def _publish_goal(self, g: Goal) -> None:
        self.node.publish(self.keys.ctrl_goal_status, "ctrl.goal_status",
                          {"id": g.id, "status": g.status, "reason": g.reason,
                           "position": g.position, "tolerance": g.tolerance})

    def _finish(self, g: Goal, status: str, reason: str) -> None:
        g.status, g.reason = status, reason
        self._publish_goal(g)
        log.info("controller: goal %s %s (%s)", g.id, status, reason)

    def _goal_reference(self, x: np.ndarray) -> np.ndarray:
        """u_ref for the active goal, or the brake/hold input when there is none."""
        g = self.goal
        if g is None or g.status != "active":
            return self.model.brake(x, self.params)
        p = self.model.position(x)
        dist = float(np.linalg.norm((p - g.position)[:2] if self.model.name == "unicycle" else p - g.position))
        slow = self.model.name != "double_integrator" or float(np.linalg.norm(x[3:6])) < self.config.reached_speed
        if dist <= g.tolerance and slow:
            self._finish(g, "reached", f"within {g.tolerance} m")
            return self.model.brake(x, self.params)
        now = time.monotonic()
        if dist < g.best_dist - 0.05:
            g.best_dist, g.t_best = dist, now
        elif now - g.t_best > self.config.stall_s:
            self._finish(g, "aborted", f"stalled: no progress for {self.config.stall_s:.0f} s at {dist:.2f} m")
            return self.model.brake(x, self.params)
        return nominal_input(self.model, x, g.position, self.params)

    # -- the control loop -----------------------------------------------------------------
    def _fresh_directions(self) -> Directions | None:
        d = self._directions
        if d is None or time.monotonic() - d[1] > self.params.perception_max_age_s:
            return None
        body = d[0]
        return Directions(np.asarray(body["d_pi"], dtype=np.float64), np.asarray(body["d_eta"], dtype=np.float64),
                          float(body["grad_norm"]))

    def tick(self, timeout: float = 0.1) -> bool:
        """Handle the newest unhandled state; False when none arrived within `timeout`."""
        with self._cv:
            if not self._cv.wait_for(lambda: self._state is not None and self._state["stamp"] != self._state_seen,
                                     timeout):
                return False
            state = self._state
            stamp = int(state["stamp"])
            self._state_seen = stamp
            deadline = state["_t_recv"] + self.params.safety_max_age_s
            self._cv.wait_for(lambda: stamp in self._terms or time.monotonic() >= deadline,
                              max(0.0, deadline - time.monotonic()))
            terms = self._terms.get(stamp)
        t0 = time.perf_counter()
        x = np.asarray(state["x"], dtype=np.float64)
        prm = self.params
        u_ref = self._goal_reference(x)
        telemetry = {"stamp": stamp, "t_wall": time.time(), "t_state": float(state.get("t", 0.0)),
                     "x": x, "u_ref": u_ref, "goal_id": self.goal.id if self.goal else None,
                     "goal_status": self.goal.status if self.goal else None,
                     "params_version": self.params_version, "model": self.model.name}
        if terms is None:
            u = self.model.brake(x, prm)
            status = "brake_no_safety"
            self.counters["brakes"] += 1
            telemetry.update(h_s=None, map_version=None)
        else:
            row_s = Row(np.asarray(terms["row_A"], dtype=np.float64), float(terms["row_b"]), float(terms["h"]))
            directions = self._fresh_directions()
            res, row_pi, row_eta = filter_input(self.model, self.qp, x, u_ref, row_s, prm, directions)
            u, status = res.u, res.status
            self.counters["perception_used"] += row_pi is not None
            telemetry.update(
                h_s=float(terms["h"]), psi1=float(terms["psi1"]), rho_min=float(terms["rho_min"]),
                map_version=int(terms["map_version"]), safety_ms=float(terms["compute_ms"]),
                h_pi=None if row_pi is None else row_pi.h, h_eta=None if row_eta is None else row_eta.h,
                delta_pi=res.delta_pi, delta_eta=res.delta_eta, lambda_s=res.lambda_s,
                lambda_pi=res.lambda_pi, lambda_eta=res.lambda_eta, mu_plus=res.mu_plus, mu_minus=res.mu_minus,
                qp_iter=res.iterations, qp_ms=res.solve_ms, safety_residual=res.safety_residual,
                perception=row_pi is not None)
        self.node.publish(self.keys.ctrl_cmd, "ctrl.cmd", {"stamp": stamp, "u": np.asarray(u, dtype=np.float64),
                                                           "status": status, "t_wall": time.time()},
                          express=True)  # the simulator waits on it: no batching delay
        telemetry.update(u=np.asarray(u, dtype=np.float64), status=status,
                         ctrl_ms=(time.perf_counter() - t0) * 1e3,
                         latency_ms=(time.time() - float(state.get("t_wall", time.time()))) * 1e3)
        self.node.publish(self.keys.ctrl_telemetry, "ctrl.telemetry", telemetry)
        self.counters["ticks"] += 1
        return True


def main(config: ControllerConfig, stop: threading.Event | None = None) -> int:
    stop = stop_on_signals(stop)
    with ServiceNode("controller", Keys(config.robot), zenoh_config(connect=config.connect)) as node:
        svc = ControllerService(config, node)
        follow_params(node, svc.on_params, get_params(node))
        node.subscribe(node.keys.sim_state, "sim.state", svc.on_state)
        node.subscribe(node.keys.safety_terms, "safety.terms", svc.on_terms)
        node.subscribe(node.keys.eig_directions, "eig.directions", svc.on_directions)
        node.subscribe(node.keys.sim_collision, "sim.collision", svc.on_collision)
        node.queryable(node.keys.ctrl_goal, svc.on_goal, kind="ctrl.goal")
        node.announce()
        print("controller: ready", flush=True)
        while not stop.is_set():
            svc.tick(timeout=0.1)
    return 0
