"""The QP controller: nominal controller + conflict-aware CBF-QP on every robot state.

    python -m services.controller --connect tcp/127.0.0.1:7447 --model double_integrator

For each `sim.state` it waits (at most `safety_max_age_s`) for the `safety.terms` of
that very state stamp, adds the perception rows when fresh `eig.directions` exist, solves
the QP and publishes `ctrl.cmd` and `ctrl.telemetry`. Watchdog: no safety terms for the
state in time -> brake at a_max (never the unfiltered nominal input); directions missing
or older than `perception_max_age_s` -> perception rows dropped, safety kept.
Goals arrive as `ctrl.goal` queries (from the gateway); the controller asks the planner
(`plan.request`) for a route before it answers, follows it (shared.planning.goals.GoalBook
with the path tracker as the nominal input), takes newer routes from `plan.path`, and asks
again when the robot strays or stalls. Status on `ctrl.goal_status`: planning -> active ->
reached | aborted (collision, stalled) | canceled, or unreachable (no route: it holds).
The status of the current goal is also re-sent every `status_every_s` (so a gateway that
restarted, or missed a message, learns it with its position and tolerance), and with
`state_dir` the goal is persisted there (goal.json, written atomically on every change): a
restarted controller resumes a goal that was planning or active (asks the planner again).
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.common import NodeConfig, background_thread, check_positive, follow_params, get_params, settle_heap
from services.controller.goal_file import GoalFile
from services.controller.look_hold import LookHold, parse_look
from services.controller.shielding import BarrierOf, ShieldMap, shield_step
from shared.params import Params
from shared.planning.goals import Goal, GoalBook
from shared.planning.path import Plan
from shared.safety.cbf import MAX_BACKUP_ROWS, Row
from shared.safety.dynamics import make_model
from shared.safety.filter import StallRelease, backup_rows_from_body, filter_input
from shared.safety.fleet import MAX_PAIR_ROWS, fleet_filter, rows_from_body
from shared.safety.perception_rows import Directions
from shared.safety.qp import ConflictAwareQP
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import MONITOR_HZ, Decimator, ServiceNode, stop_on_signals
from shared.wire.validate import epoch_of

log = logging.getLogger("splatpilot.controller")
TERMS_KEPT = 64  # safety terms kept for states not yet handled (a tick waits for its state's own)
PLAN_RETRY_S = 0.25  # a required planner that did not answer is asked again after this
PARAMS_KEPT = 8  # params versions remembered for the shield (a change in flight needs the one before)


@dataclass(frozen=True)
class ControllerConfig(NodeConfig):  # connect, robot
    model: str = "double_integrator"
    height: float = 0.5
    stall_s: float = 30.0  # abort a goal whose route has not shortened by 5 cm for this long
    reached_speed: float = 0.1  # double integrator: also slower than this to count as reached [m/s]
    plan_timeout_s: float = 25.0  # how long a goal waits for the planner's first route
    planner: str = "optional"  # "required": no planner answer -> the goal is aborted;
    #                            "optional": fly straight to the goal, the filter the only guard
    state_dir: str | None = None  # goal.json: the current goal, resumed after a restart
    status_every_s: float = 1.0  # re-send the current goal's status this often
    monitor_hz: float = MONITOR_HZ  # telemetry also copied to ctrl/telemetry_slow once per 1/hz slot (0: none)
    site: str | None = None  # a fleet's site: the map keys (the shield's map) are <prefix>/<site>/map/*

    def __post_init__(self) -> None:
        check_positive(self, "stall_s", "plan_timeout_s", "status_every_s")
        if not (math.isfinite(self.monitor_hz) and self.monitor_hz >= 0):
            raise ValueError(f"monitor_hz: expected a finite number >= 0, got {self.monitor_hz!r}")


class ControllerService:
    def __init__(self, config: ControllerConfig, node: ServiceNode) -> None:
        if config.planner not in ("required", "optional"):
            raise ValueError(f"planner: expected 'required' or 'optional', got {config.planner!r}")
        self.config = config
        self.node = node
        self.keys = node.keys
        self.model = make_model(config.model, height=config.height)
        self.qp = ConflictAwareQP(self.model.m, max_hard=MAX_BACKUP_ROWS)  # room for the backup set's rows
        # with a fleet's pair rows in the terms (shared.safety.fleet): the same QP, room for them as hard rows
        self.fleet_qp = ConflictAwareQP(self.model.m, max_hard=MAX_PAIR_ROWS + MAX_BACKUP_ROWS)
        self._monitor = Decimator(config.monitor_hz)  # which telemetry records go to ctrl/telemetry_slow too
        self.params = Params()
        self.params_version = 0
        # the last few params versions heard, by version: the shield checks a state's terms with the
        # parameters the safety service computed them with (shielding.shield_step)
        self.params_seen: dict[int, Params] = {0: self.params}
        self.book = GoalBook(self.model, self._publish_goal, stall_s=config.stall_s,
                             reached_speed=config.reached_speed)
        self._goal_lock = threading.RLock()  # goal queries, plan messages and the tick
        self._cv = threading.Condition()
        self._state: dict | None = None  # latest state body (+ "_t_recv")
        self._state_seen = -1
        # safety terms by (epoch, stamp) of the state they answer: a restarted simulator's stamps start
        # again at 0, so a stamp alone may name a state of the run before
        self._terms: dict[tuple[str | None, int], dict] = {}
        self._directions: tuple[dict, float] | None = None
        # set by services.fused: the safety terms of a state computed in this process (None: none,
        # brake), instead of waiting for them on the bus
        self.terms_of: Callable[[dict], dict | None] | None = None
        self._goal_writer: GoalFile | None = None  # goal.json, written off the tick's thread
        # the tick-to-tick shield (services.controller.shielding): the map it follows, or (services.fused)
        # the safety core's barrier of a map version
        self.shield_map = ShieldMap(node, node.keys)
        self.barrier_of: BarrierOf = self.shield_map.barrier_for
        self.shield_checked = False  # the last tick ran the exact shield (telemetry)
        self.counters = {"ticks": 0, "brakes": 0, "skipped_states": 0, "perception_used": 0,
                         "shield_checks": 0, "shield_brakes": 0, "shield_unchecked": 0,
                         "plans": 0, "replan_requests": 0, "bad_plans": 0,
                         "bad_states": 0, "old_states": 0, "bad_directions": 0, "perception_releases": 0}
        # no progress with a goal active: the perception rows are let go for a while and the route is
        # asked for again (issue 34: a unicycle the rows held at a wall)
        self.release = StallRelease()
        self.look = LookHold()  # a look_then_pass route's hold at its viewpoint (look_hold.py)

    @property
    def goal(self) -> Goal | None:
        return self.book.goal

    # -- inputs (Zenoh threads) -----------------------------------------------------------
    def on_state(self, body: dict) -> None:
        stamp, x = body.get("stamp"), body.get("x")
        if isinstance(stamp, bool) or not isinstance(stamp, int) or stamp < 0:
            self.counters["bad_states"] += 1
            return
        try:
            xa = np.asarray(x, dtype=np.float64)
        except (TypeError, ValueError):
            xa = None
        if xa is None or xa.shape != (self.model.n,) or not np.isfinite(xa).all():
            self.counters["bad_states"] += 1
            return
        body["_t_recv"] = time.monotonic()
        body["_t_recv_wall"] = time.time()  # for the state hop in the telemetry (same host, same clock)
        with self._cv:
            last = self._state
            if last is not None and body.get("epoch") == last.get("epoch") and stamp <= int(last["stamp"]):
                self.counters["old_states"] += 1  # back in time (reordered or replayed): ignored
                return
            if self._state is not None and self._state["stamp"] != self._state_seen:
                self.counters["skipped_states"] += 1
            self._state = body
            self._cv.notify_all()

    def on_terms(self, body: dict) -> None:
        with self._cv:
            self._terms[(epoch_of(body), int(body["stamp"]))] = body
            if len(self._terms) > TERMS_KEPT:  # the oldest arrivals go (not the smallest stamps: after a
                for k in list(self._terms)[:-TERMS_KEPT // 2]:  # simulator restart those are the new run's)
                    del self._terms[k]
            self._cv.notify_all()

    def on_directions(self, body: dict) -> None:
        # shapes and finiteness are checked on arrival (shared.wire.validate); all three must be there
        if any(body.get(f) is None for f in ("d_pi", "d_eta", "grad_norm")):
            self.counters["bad_directions"] += 1
            return
        self._directions = (body, time.monotonic())

    def on_params(self, body: dict) -> None:
        if int(body["version"]) == self.params_version:
            return
        try:
            self.params = Params().updated(**dict(body["params"]))
            self.params_version = int(body["version"])
            self.params_seen[self.params_version] = self.params
            while len(self.params_seen) > PARAMS_KEPT:
                self.params_seen.pop(next(iter(self.params_seen)))
        except (ValueError, TypeError) as e:
            log.warning("controller: ignored params version %s: %s", body.get("version"), e)

    def params_of(self, version: object) -> Params | None:
        """The Params of a params version heard lately (None: not known here)."""
        if isinstance(version, bool) or not isinstance(version, int):
            return None
        return self.params_seen.get(version)

    def on_collision(self, body: dict) -> None:
        with self._goal_lock:
            self.book.abort(f"collision at {np.round(np.asarray(body['position']), 3).tolist()}")

    def on_plan(self, body: dict) -> None:
        """plan.path: a (re)planned route; followed if it is for the current goal and newer."""
        try:
            plan = Plan.from_body(body)
            version = int(body["plan_version"])
            kind, look = parse_look(body)
        except (ValueError, TypeError) as e:
            self.counters["bad_plans"] += 1
            log.warning("controller: ignored a plan: %s", e)
            return
        with self._goal_lock:
            if self.book.planned(str(body.get("goal_id")), plan, version, self.params):
                self.counters["plans"] += 1
                self.look.followed(str(body.get("goal_id")), version, kind, look)

    def on_goal(self, body: dict) -> dict:
        op = body.get("op")
        gid = str(body.get("id"))
        if op == "set":
            with self._goal_lock:
                g = self.book.set(gid, body.get("position"), body.get("heading"), body.get("tolerance") or 0.2)
            self._request_plan(g)  # waits for the first route (the gateway waits on this reply)
            with self._goal_lock:
                return {"id": gid, "status": g.status, "reason": g.reason, "plan_version": g.plan_version}
        if op == "cancel":
            with self._goal_lock:
                g = self.book.cancel(gid)
            return {"id": gid, "status": g.status}
        raise ValueError(f"op: expected 'set' or 'cancel', got {op!r}")

    # -- goal bookkeeping (shared.planning.goals) -----------------------------------------
    def _publish_goal(self, g: Goal) -> None:
        self.node.publish(self.keys.ctrl_goal_status, "ctrl.goal_status",
                          {"id": g.id, "status": g.status, "reason": g.reason, "position": g.position,
                           "tolerance": g.tolerance, "plan_version": g.plan_version})
        log.info("controller: goal %s %s (%s)", g.id, g.status, g.reason)
        self._persist_goal(g)

    def send_goal_status(self) -> None:
        """Re-send the current goal's status (the gateway reconciles with it)."""
        with self._goal_lock:
            g = self.book.goal
            if g is not None:
                self.node.publish(self.keys.ctrl_goal_status, "ctrl.goal_status",
                                  {"id": g.id, "status": g.status, "reason": g.reason, "position": g.position,
                                   "heading": g.heading, "tolerance": g.tolerance, "plan_version": g.plan_version,
                                   "repeat": True})

    def _goal_file(self) -> Path | None:
        return Path(self.config.state_dir) / "goal.json" if self.config.state_dir else None

    def _persist_goal(self, g: Goal) -> None:
        path = self._goal_file()
        if path is None:
            return
        if self._goal_writer is None:
            self._goal_writer = GoalFile(path)
            writer = self._goal_writer
            self.node.degraded["disk"] = lambda: writer.disk.reason
        self._goal_writer.put({"id": g.id, "position": [float(v) for v in g.position], "heading": g.heading,
                               "tolerance": g.tolerance, "status": g.status, "reason": g.reason,
                               "t_wall": time.time()})

    def flush_goal(self, timeout: float = 5.0) -> bool:
        """Wait until the newest goal record is on disk (True), or timeout (False)."""
        return self._goal_writer is None or self._goal_writer.flush(timeout)

    def resume_goal(self) -> Goal | None:
        """The goal of goal.json, set again and planned (in a thread) if it was planning or active."""
        path = self._goal_file()
        if path is None or not path.exists():
            return None
        try:
            rec = json.loads(path.read_text())
            if rec.get("status") not in ("planning", "active"):
                return None
            with self._goal_lock:
                g = self.book.set(str(rec["id"]), rec["position"], rec.get("heading"), float(rec["tolerance"]))
        except (OSError, ValueError, KeyError, TypeError) as e:
            log.warning("controller: not resuming the goal in %s: %s", path, e)
            return None
        log.info("controller: resuming goal %s (was %s)", g.id, rec.get("status"))
        threading.Thread(target=self._request_plan, args=(g,), daemon=True, name="resume").start()
        return g

    def _robot_position(self) -> np.ndarray | None:
        st = self._state
        if st is None:
            return None
        return self.model.position(np.asarray(st["x"], dtype=np.float64))

    def _request_plan(self, g: Goal) -> None:
        """Ask the planner for a route from where the robot is to goal g and follow it."""
        background_thread()  # on its own thread: waiting for a route never holds a CPU against the tick
        deadline = time.monotonic() + self.config.plan_timeout_s
        while True:
            body = {"goal_id": g.id, "goal": g.position, "start": self._robot_position()}
            replies = self.node.get(self.keys.plan_request, "plan.request", body,
                                    timeout=max(0.1, deadline - time.monotonic()), reply_kind="plan.path")
            if replies or self.config.planner != "required" or time.monotonic() >= deadline:
                break
            # no planner answered at once: with one required, it is restarting (a crash, a stall
            # kill); the goal waits for it, planning, until plan_timeout_s (chaos soak: a goal
            # posted while the planner restarted was aborted within 0.5 s)
            with self._goal_lock:
                if self.book.goal is not g or g.status != "planning":
                    return  # replaced or canceled meanwhile
            time.sleep(PLAN_RETRY_S)
        reply = replies[0] if replies else None
        with self._goal_lock:
            if reply is None:  # no planner in the graph: fly straight only when allowed to
                if g.status == "planning" and self.book.goal is g:
                    if self.config.planner == "optional":
                        self.book.fly_direct(g.id, "no planner answered: nominal controller straight to the goal")
                    else:
                        self.book.abort("no planner answered")
                return
            if "error" in reply and not reply.get("ok", True):  # the planner answered but could not plan
                self.book.refuse(g.id, f"planner error: {str(reply.get('error'))[:300]}")
                return
            self.on_plan(reply)

    def _replan_async(self) -> None:
        g = self.book.goal
        if g is None:
            return
        self.counters["replan_requests"] += 1
        threading.Thread(target=self._request_plan, args=(g,), daemon=True, name="replan").start()

    # -- the control loop -----------------------------------------------------------------
    def _fresh_directions(self) -> Directions | None:
        d = self._directions
        if d is None or time.monotonic() - d[1] > self.params.perception_max_age_s:
            return None
        body = d[0]
        eig = body.get("eig")  # |grad I| / I in the adaptive gain when the EIG is known (shared.safety.cbf)
        return Directions(np.asarray(body["d_pi"], dtype=np.float64), np.asarray(body["d_eta"], dtype=np.float64),
                          float(body["grad_norm"]), eig=float(eig) if isinstance(eig, (int, float)) else float("nan"))

    def _shield(self, x: np.ndarray, u: np.ndarray, status: str, terms: dict, prm: Params,
                absent: str) -> tuple[np.ndarray, str, bool]:
        """The QP's answer through the backup shield where the terms ask for it (shielding.shield_step)."""
        u, status, braked, checked = shield_step(self.model, x, np.asarray(u, dtype=np.float64), status, terms, prm,
                                                 self.params_of, self.barrier_of, absent)
        self.counters["shield_checks"] += checked
        self.shield_checked = checked  # this tick's, for its telemetry
        self.counters["shield_brakes"] += braked
        if status == "brake_shield_unchecked":
            self.counters["shield_unchecked"] += 1
            self.counters["brakes"] += 1
        return u, status, braked

    def command(self, x: np.ndarray, u_ref: np.ndarray, terms: dict | None, prm: Params, goal: np.ndarray | None,
                directions: Directions | None) -> tuple:
        """One state's command from its safety terms (None: brake): (u, status, shielded, the QP's
        result, the perception rows, the fleet's pair rows); the QP's answer goes through the shield."""
        res = row_pi = row_eta = pairs = None
        shielded = self.shield_checked = False
        if terms is None:
            u = self.model.brake(x, prm)
            status = "brake_no_safety"
            self.counters["brakes"] += 1
        elif terms.get("pair_A") is not None:  # a fleet: map row + pair rows (shared.safety.fleet), perception soft
            row_s = Row(np.asarray(terms["row_A"], dtype=np.float64), float(terms["row_b"]), float(terms["h"]))
            try:
                pairs = rows_from_body(terms, self.model.m)
            except (ValueError, TypeError):
                pairs = None
            extra = backup_rows_from_body(terms, self.model.m)
            if pairs is None or extra is None or self.model.position_relative_degree != 2:
                u, status = self.model.brake(x, prm), "brake_bad_pairs"
                self.counters["brakes"] += 1
            else:
                fres, _ = fleet_filter(self.model, self.fleet_qp, x, u_ref, row_s, pairs, prm,  # type: ignore[arg-type]
                                       goal=goal, directions=directions, extra=extra)
                u, status, shielded = self._shield(x, fres.u, fres.status, terms, prm, "check")
        else:
            row_s = Row(np.asarray(terms["row_A"], dtype=np.float64), float(terms["row_b"]), float(terms["h"]))
            extra = backup_rows_from_body(terms, self.model.m)
            if extra is None:  # malformed further rows: never fly on the primary row alone
                u, status = self.model.brake(x, prm), "brake_bad_terms"
                self.counters["brakes"] += 1
            else:
                res, row_pi, row_eta = filter_input(self.model, self.qp, x, u_ref, row_s, prm, directions, extra)
                u, status, shielded = self._shield(x, res.u, res.status, terms, prm, "check")
                self.counters["perception_used"] += row_pi is not None
        return u, status, shielded, res, row_pi, row_eta, pairs

    def tick(self, timeout: float = 0.1) -> bool:
        """Handle the newest unhandled state; False when none arrived within `timeout`."""
        with self._cv:
            if not self._cv.wait_for(lambda: self._state is not None and self._state["stamp"] != self._state_seen,
                                     timeout):
                return False
            state = self._state
            t_woke = time.monotonic()
            stamp = int(state["stamp"])
            self._state_seen = stamp
            if self.terms_of is None:
                deadline = state["_t_recv"] + self.params.safety_max_age_s
                key = (epoch_of(state), stamp)
                self._cv.wait_for(lambda: key in self._terms or time.monotonic() >= deadline,
                                  max(0.0, deadline - time.monotonic()))
                terms = self._terms.get(key)
        if self.terms_of is not None:  # safety in this process (services.fused): this state's terms, in line
            terms = self.terms_of(state)
        t0 = time.perf_counter()
        x = np.asarray(state["x"], dtype=np.float64)
        prm = self.params
        with self._goal_lock:
            # the release's state from the last tick: while it holds, a unicycle rejoins its route
            u_ref, replan = self.book.reference(x, prm, rejoin=self.release.released)
            g = self.book.goal
        active = g is not None and g.status == "active"
        rows_ok = self.release.use_rows(time.monotonic(), self.model.position(x), active)
        if self.release.just_released:
            self.counters["perception_releases"] += 1
            replan = True
        hold, ask = self.look.step(g.id if g else None, active, self.model.position(x))
        if hold:  # at the viewpoint: brake and look (the stall replans wait: holding is not stalling)
            u_ref, replan = self.model.brake(x, prm), False
        replan = replan or ask
        if replan:
            self._replan_async()
        goal = None if g is None else g.position
        u, status, shielded, res, row_pi, row_eta, pairs = self.command(x, u_ref, terms, prm, goal,
                                                                        self._fresh_directions() if rows_ok else None)
        u = np.asarray(u, dtype=np.float64)
        cmd = {"stamp": stamp, "u": u, "status": status, "t_wall": time.time()}
        if self.look.look_yaw is not None:  # the camera at the passage, approaching or holding (look_hold.py)
            cmd["look_yaw"] = self.look.look_yaw
        self.node.publish(self.keys.ctrl_cmd, "ctrl.cmd", cmd, express=True)  # the simulator waits on it
        t_put = time.monotonic()
        # the telemetry is built after the command is out: it is not on the state -> command path
        telemetry = {"stamp": stamp, "t_wall": time.time(), "t_state": float(state.get("t", 0.0)),
                     "x": x, "u_ref": u_ref, "goal_id": g.id if g else None,
                     "goal_status": g.status if g else None, "plan_version": g.plan_version if g else 0,
                     "params_version": self.params_version, "model": self.model.name,
                     "plan_kind": self.look.plan_kind, "look_hold": hold}
        if terms is None:
            telemetry.update(h_s=None, map_version=None)
        elif terms.get("pair_A") is not None:
            telemetry.update(h_s=float(terms["h"]), map_version=int(terms["map_version"]),
                             n_pairs=len(pairs[0]) if pairs else 0,
                             h_pair_min=min(pairs[2]) if pairs and pairs[2] else None)
        elif res is not None:
            telemetry.update(
                h_s=float(terms["h"]), psi1=float(terms["psi1"]), rho_min=float(terms["rho_min"]),
                safety_params_version=terms.get("params_version"), safety_mode=terms.get("safety_mode"),
                map_version=int(terms["map_version"]), safety_ms=float(terms["compute_ms"]),
                h_pi=None if row_pi is None else row_pi.h, h_eta=None if row_eta is None else row_eta.h,
                delta_pi=res.delta_pi, delta_eta=res.delta_eta, lambda_s=res.lambda_s,
                lambda_pi=res.lambda_pi, lambda_eta=res.lambda_eta, mu_plus=res.mu_plus, mu_minus=res.mu_minus,
                qp_iter=res.iterations, qp_ms=res.solve_ms, safety_residual=res.safety_residual,
                qp_warm_failures=self.qp.n_warm_failures, qp_cold_rescues=self.qp.n_cold_rescues,
                perception=row_pi is not None)
        t_sent = state.get("t_wall")
        t_sent = float(t_sent) if isinstance(t_sent, (int, float)) and math.isfinite(t_sent) else None
        telemetry.update(u=u, status=status, shielded=shielded, shield_checked=self.shield_checked,
                         ctrl_ms=(time.perf_counter() - t0) * 1e3,
                         latency_ms=None if t_sent is None else (time.time() - t_sent) * 1e3,
                         # the loop's own state link (sim -> this process's callback), then the
                         # callback -> tick thread hand-off: docs/design/loop.md, "What runs"
                         state_hop_ms=None if t_sent is None else (state["_t_recv_wall"] - t_sent) * 1e3,
                         handoff_ms=(t_woke - state["_t_recv"]) * 1e3,
                         # tick thread awake -> its command put: the terms (in line, or the wait for
                         # them), the QP and the shield
                         tick_ms=(t_put - t_woke) * 1e3)
        self.node.publish(self.keys.ctrl_telemetry, "ctrl.telemetry", telemetry,
                          copy_to=self.keys.ctrl_telemetry_slow if self._monitor.due() else None)
        self.counters["ticks"] += 1
        return True


def main(config: ControllerConfig, stop: threading.Event | None = None) -> int:
    stop = stop_on_signals(stop)
    with ServiceNode("controller", Keys(config.robot, site=config.site), zenoh_config(connect=config.connect)) as node:
        svc = ControllerService(config, node)
        for name in ("shield_checks", "shield_brakes", "shield_unchecked"):  # in the heartbeat (a fleet's check)
            node.gauges[name] = lambda n=name: svc.counters[n]
        node.gauges["shield_map_loads"] = lambda: svc.shield_map.loads  # 0: every "check" brakes (no map yet)
        follow_params(node, svc.on_params, get_params(node))
        node.subscribe(node.keys.sim_state, "sim.state", svc.on_state)
        node.subscribe(node.keys.safety_terms, "safety.terms", svc.on_terms)
        node.subscribe(node.keys.eig_directions, "eig.directions", svc.on_directions)
        node.subscribe(node.keys.sim_collision, "sim.collision", svc.on_collision)
        node.subscribe(node.keys.plan_path, "plan.path", svc.on_plan)
        node.subscribe(node.keys.map_version, "map.version", svc.shield_map.on_map_version)
        node.queryable(node.keys.ctrl_goal, svc.on_goal, kind="ctrl.goal")
        threading.Thread(target=svc.shield_map.follow, args=(stop,), daemon=True, name="shield-map").start()
        settle_heap()  # the loop's GC passes scan only what the loop allocates
        node.announce()
        print("controller: ready", flush=True)
        svc.resume_goal()
        next_status = time.monotonic() + config.status_every_s
        while not stop.is_set():
            svc.tick(timeout=0.1)
            if time.monotonic() >= next_status:
                next_status = time.monotonic() + config.status_every_s
                svc.send_goal_status()
        svc.flush_goal()  # the last status on disk before the process goes
    return 0
