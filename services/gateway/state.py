"""The gateway's state: its configuration (`GatewayConfig`), the stall rules of the health
panel, and `Gateway`, everything the endpoints share (parameters, goal table, heartbeats, map
version, plan, WebSocket clients); its public methods are the endpoints' only way in.

The gateway owns the parameter set: it keeps the current `shared.params.Params` with a version,
publishes {"version", "params", "epoch"} on `keys.params` after each accepted change and again
at 1 Hz (late joiners sync), and answers gets on `keys.params` with the same body.

Threads: Zenoh callbacks run on Zenoh's threads; they touch shared state under `self._lock` and
reach asyncio only through `loop.call_soon_threadsafe`. Blocking Zenoh gets from endpoints go
through `asyncio.to_thread`.

Layout of the gateway: this file (state), stores.py (the parameter and goal files on disk),
deps.py (the token check and error format), routes_*.py (the endpoints, which import this
module), app.py (the FastAPI app built from the routes, and `main`).
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import json
import logging
import math
import os
import threading
import time
import uuid
from dataclasses import dataclass
from typing import Any

import numpy as np

from services.gateway.convert import small_fields, to_jsonable
from services.gateway.fleet import FleetView
from services.gateway.stores import GoalSaver, goals_text, load_goals, load_params, save_params, write_text
from shared.wire.codec import GOAL_STATUSES
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode
from shared.wire.stall import BUS_GAP_S, StallRule, StallWatch

log = logging.getLogger("splatpilot.gateway")

# The stall rules of deploy/graph.toml, for the health panel's stall flag
# (tests/services/test_gateway_goals_persist.py checks they match the graph). A service
# without a rule is flagged only when its heartbeat stops while its liveliness token is held.
STALL_RULES: dict[str, StallRule] = {
    "gateway": StallRule(after_s=10.0),
    "safety": StallRule(after_s=0.8, input="sim/state", output="safety/terms"),
    "map_store": StallRule(after_s=10.0),
    "simulator": StallRule(after_s=0.8, output="sim/state"),
    "controller": StallRule(after_s=0.8, input="sim/state", output="ctrl/cmd"),
    "recorder": StallRule(after_s=10.0),
    "planner": StallRule(after_s=10.0),
}
HEARTBEAT_STALE_S = 3.0  # no heartbeat for this long (no rule): stalled while its token is held
NO_RULE = StallRule(after_s=HEARTBEAT_STALE_S)


@dataclass
class GatewayConfig:
    host: str = "127.0.0.1"
    port: int = 8080  # 0: any free port (printed at start)
    robot: str = "r0"
    prefix: str = "splatpilot"
    zenoh_connect: list[str] | None = None
    zenoh_listen: list[str] | None = None
    zenoh_mode: str | None = None
    zenoh_config_file: str | None = None
    token: str | None = None  # None: $SPLATPILOT_TOKEN, else generated and printed
    request_timeout_s: float = 1.0  # Zenoh get timeout for sim control, map, cancel
    goal_timeout_s: float = 30.0  # a new goal: the controller answers once the planner has a route (<= 25 s)
    params_publish_hz: float = 1.0
    sim_state_ws_hz: float = 10.0  # sim state records on /telemetry are decimated to this
    ws_queue: int = 256  # per-client backlog; the oldest record is dropped when full
    params_file: str | None = None  # persist accepted params (JSON) across restarts
    goals_file: str | None = None  # persist the goal table (JSON, atomic) across restarts
    max_goals: int = 1000
    goal_stale_s: float = 3.0  # a planning/active goal not heard of for this long shows as "unknown"
    stall_rules: dict[str, StallRule] | None = None  # None: STALL_RULES
    log_level: str = "info"
    robots: tuple[str, ...] = ()  # a fleet: robots addressed by id (/robots/{id}/...; services.gateway.fleet)
    params_rate_hz: float = 1.0  # accepted parameter changes per second and client (then 429, Retry-After)
    params_burst: int = 10  # ... after a burst of this many
    goal_margin_m: float = 2.0  # a goal may lie this far outside the splat centres' bounds (the planner's pad)
    allow_origins: tuple[str, ...] = ()  # WebSocket Origins allowed besides the gateway's own ("*": any)


# ----------------------------------------------------------------------------- state


class Gateway:
    """Everything the endpoints share. Zenoh callbacks and endpoints meet under `_lock`."""

    def __init__(self, config: GatewayConfig) -> None:
        self.config = config
        self.keys = Keys(config.robot, config.prefix)
        self.epoch = uuid.uuid4().hex[:8]
        self.started = time.time()
        self._lock = threading.Lock()
        self.params, self.params_version = load_params(config.params_file)
        self.goals: collections.OrderedDict[str, dict] = load_goals(config.goals_file)
        self._saver = GoalSaver(self.save_goals)  # writes the table when it changed (started with goals_file)
        self.heartbeats: dict[str, dict] = {}  # service -> its last heartbeat body and arrival time
        # heartbeats -> stall verdicts (shared/wire/stall.py, as the supervisor's); its own heartbeat comes back
        # through its own session, router or not: it is not proof that the others can be heard
        self.stall = StallWatch(ignore=("gateway", os.getpid()))
        self.services: dict[str, dict] = {}
        self.map_version: Any = None
        self.map_version_stamp: float | None = None
        self.plan: dict | None = None  # the newest plan.path, decimated for the dashboard
        self.acting: dict[str, tuple[int, float]] = {}  # service -> (params version it acts on, when seen)
        self.loop: asyncio.AbstractEventLoop | None = None
        self.clients: set[asyncio.Queue[str]] = set()
        self.ws_dropped = 0
        self._last_sim_state = -math.inf
        self.points_cache: dict[tuple, dict] = {}  # (map version, max) -> /map/points body
        self.bounds_cache: tuple[Any, float, Any] | None = None  # (map version, when, bounds): guards.map_bounds
        cfg = zenoh_config(listen=config.zenoh_listen, connect=config.zenoh_connect,
                           mode=config.zenoh_mode, config_file=config.zenoh_config_file)
        self.node = ServiceNode("gateway", self.keys, cfg, logger=log)
        self.fleet = FleetView(config.robots, config.prefix) if config.robots else None

    # -- the goal table on disk (services/gateway/stores.py)
    def save_goals(self) -> None:
        """Write the goal table to goals_file atomically (temp file, fsync, rename)."""
        path = self.config.goals_file
        if not path:
            return
        with self._lock:
            text = goals_text(self.goals.values())
        write_text(path, text)

    def params_body(self) -> dict:
        with self._lock:
            return {"version": self.params_version, "params": self.params.as_dict(), "epoch": self.epoch}

    def publish_params(self) -> None:
        with self._lock:  # under the lock: a re-publish never overtakes a newer version
            self.node.publish(self.keys.params, "params",
                              {"version": self.params_version, "params": self.params.as_dict(), "epoch": self.epoch})

    def apply_params(self, changes: dict[str, Any]) -> dict:
        """All or nothing: validate, persist, then commit and publish. Raises ValueError."""
        with self._lock:
            if not changes:
                return {"version": self.params_version, "params": self.params.as_dict(), "epoch": self.epoch}
            new = self.params.updated(**changes)
            version = self.params_version + 1
            save_params(self.config.params_file, new, version)
            self.params, self.params_version = new, version
            body = {"version": version, "params": new.as_dict(), "epoch": self.epoch}
            self.node.publish(self.keys.params, "params", body)
        log.info("gateway: params version %d: %s", version, sorted(changes))
        return body

    # -- Zenoh callbacks (Zenoh threads)
    def on_alive(self, service: str, alive: bool) -> None:
        with self._lock:
            self.services[service] = {"alive": alive, "since": time.time(), "since_mono": time.monotonic()}

    def on_goal_status(self, body: dict) -> None:
        gid, status = str(body["id"]), body["status"]
        if status not in GOAL_STATUSES:
            raise ValueError(f"goal {gid}: unknown status {status!r}")
        with self._lock:
            rec = self.goals.get(gid)
            if rec is None:  # a goal set by someone else, or before a gateway restart
                rec = self._new_goal(gid, None, None, None)
            for name in ("position", "heading", "tolerance"):  # the controller sends what it pursues
                value = body.get(name)
                if rec.get(name) is None and value is not None:
                    rec[name] = np.asarray(value, dtype=np.float64).tolist() if name == "position" else float(value)
            before = (rec["status"], rec.get("reason"), rec.get("position"), rec.get("tolerance"), rec.get("heading"))
            if not (body.get("repeat") and rec["status"] == status):
                rec["updated"] = time.time()
            rec.update(status=status, reason=body.get("reason"), heard=time.time())
            changed = before != (rec["status"], rec.get("reason"), rec.get("position"), rec.get("tolerance"),
                                 rec.get("heading"))
        if changed:
            self._saver.mark()
        self.fan_out("ctrl.goal_status", body)

    def on_health(self, body: dict) -> None:
        """A heartbeat health/<name>: keep it, and feed it to the stall verdicts."""
        now = time.monotonic()
        name = str(body.get("service"))
        rule = self._rules().get(name, NO_RULE)
        with self._lock:
            self.heartbeats[name] = {"body": body, "at": now}
            self.stall.heartbeat(now, body, body.get("pid"), rule.output)  # judged by its newest process

    def _rules(self) -> dict[str, StallRule]:
        return self.config.stall_rules if self.config.stall_rules is not None else STALL_RULES

    def on_map_version(self, body: dict) -> None:
        with self._lock:
            self.map_version, self.map_version_stamp = body["version"], time.time()
        self.fan_out("map.version", body)

    def on_plan(self, body: dict) -> None:
        """plan.path: keep the newest (every 4th sample: 20 cm) for GET /plan and the dashboard."""
        pts = np.asarray(body.get("points", np.empty((0, 3))), dtype=np.float64)
        if pts.ndim != 2 or (len(pts) and pts.shape[1] != 3) or len(pts) > 200_000 or not np.isfinite(pts).all():
            raise ValueError(f"plan.path points: expected finite [K, 3] (K <= 200000), got shape {list(pts.shape)}")
        keep = pts[::4] if len(pts) <= 8 else np.vstack([pts[:-1:4], pts[-1:]])
        rec = {"goal_id": str(body.get("goal_id")), "plan_version": int(body["plan_version"]), "ok": bool(body["ok"]),
               "reason": str(body.get("reason", ""))[:200], "detail": str(body.get("detail", ""))[:500],
               "map_version": body.get("map_version"), "points": keep.tolist(), "received": time.time(),
               **_decision_of(body)}
        with self._lock:
            self.plan = rec
        self._saw_params_version("planner", body.get("params_version"))
        self.fan_out("plan.path", rec)

    def _saw_params_version(self, who: str, version: Any) -> None:
        if isinstance(version, int) and not isinstance(version, bool):
            with self._lock:
                self.acting[who] = (version, time.time())

    def on_telemetry(self, body: dict) -> None:
        self._saw_params_version("controller", body.get("params_version"))
        self._saw_params_version("safety", body.get("safety_params_version"))
        self.fan_out("ctrl.telemetry", body)

    def params_acting(self) -> dict:
        """The parameter version each service last reported acting on, and the ones that differ
        from the gateway's (seen within the last 5 s; a service that restarted with an old set,
        or a forged parameter message, shows here: GET /health, params_acting)."""
        now = time.time()
        with self._lock:
            seen = {k: {"version": v, "age_s": now - t} for k, (v, t) in self.acting.items()}
            current = self.params_version
        mismatch = sorted(k for k, s in seen.items() if s["age_s"] <= 5.0 and s["version"] != current)
        return {"version": current, "services": seen, "mismatch": mismatch}

    def plan_body(self) -> dict | None:
        with self._lock:
            return None if self.plan is None else dict(self.plan)

    def on_sim_state(self, body: dict) -> None:
        now = time.monotonic()
        if now - self._last_sim_state < 1.0 / self.config.sim_state_ws_hz:
            return
        self._last_sim_state = now
        self.fan_out("sim.state", body)

    def fan_out(self, topic: str, body: dict) -> None:
        """Hand one record to every WebSocket client (called from any thread)."""
        loop = self.loop
        if loop is None or not self.clients:
            return
        text = json.dumps({"topic": topic, "body": to_jsonable(body)}, allow_nan=False)
        with contextlib.suppress(RuntimeError):  # the loop is closing
            loop.call_soon_threadsafe(self._fan_out_in_loop, text)

    def _fan_out_in_loop(self, text: str) -> None:
        for q in list(self.clients):
            if q.full():
                with contextlib.suppress(asyncio.QueueEmpty):
                    q.get_nowait()
                self.ws_dropped += 1
            q.put_nowait(text)

    # -- goals (the endpoints' API; every method takes the lock itself)
    def _new_goal(self, gid: str, position: list[float] | None, heading: float | None, tolerance: float | None) -> dict:
        """Under the lock: a pending record, the oldest dropped beyond max_goals."""
        rec = {"id": gid, "status": "pending", "reason": None, "position": position, "heading": heading,
               "tolerance": tolerance, "created": time.time(), "updated": time.time()}
        self.goals[gid] = rec
        while len(self.goals) > self.config.max_goals:
            self.goals.popitem(last=False)
        return rec

    def add_goal(self, gid: str, position: list[float], heading: float | None, tolerance: float) -> None:
        """Record a goal as pending before it is forwarded to the controller."""
        with self._lock:
            self._new_goal(gid, position, heading, tolerance)
        self._saver.mark()

    def drop_goal(self, gid: str) -> None:
        """Forget a goal that the controller never took."""
        with self._lock:
            self.goals.pop(gid, None)
        self._saver.mark()

    def goal_accepted(self, gid: str, status: str, reason: str = "") -> None:
        """The controller took the goal; a status message may have come first (then it wins)."""
        with self._lock:
            rec = self.goals.get(gid)
            if rec is not None and rec["status"] in ("pending", "planning"):
                rec.update(status=status, updated=time.time())
                if reason:
                    rec["reason"] = reason
        self._saver.mark()

    def goal_canceled(self, gid: str) -> None:
        """The controller canceled the goal at our request."""
        with self._lock:
            rec = self.goals.get(gid)
            if rec is not None and rec["status"] in ("pending", "active"):
                rec.update(status="canceled", reason=rec.get("reason") or "canceled by request", updated=time.time())
        self._saver.mark()

    def _shown(self, rec: dict) -> dict:
        """A copy of a goal record as shown: a planning or active goal that the controller has not
        mentioned for goal_stale_s (it re-sends the current goal every second) is "unknown": no one
        is known to pursue it (a controller restarting resumes it, and it shows active again)."""
        out = dict(rec)
        heard = rec.get("heard") or rec.get("updated") or 0.0
        if rec["status"] in ("planning", "active") and time.time() - heard > self.config.goal_stale_s:
            out.update(status="unknown", reason=f"no status from the controller for {time.time() - heard:.0f} s "
                                                f"(was {rec['status']}: {rec.get('reason')})")
        return out

    def goal(self, gid: str) -> dict | None:
        with self._lock:
            rec = self.goals.get(gid)
            return self._shown(rec) if rec is not None else None

    def goals_list(self) -> list[dict]:
        """Copies of the known goals, oldest first."""
        with self._lock:
            return [self._shown(r) for r in self.goals.values()]

    # -- health, requests, caches, clients
    def heartbeats_view(self) -> dict[str, dict]:
        """Each service's last heartbeat as the health panel shows it: alive (its liveliness token),
        heartbeat_age_s, seq, pid, sent/received/handled counters, gauges, degraded (why it runs degraded,
        {"disk": ...}), and a stall flag with its
        reason: the verdict of shared/wire/stall.py's StallWatch under the graph's rule (STALL_RULES;
        without one, only a heartbeat missing for HEARTBEAT_STALE_S), the supervisor's own logic,
        while its token is held. The flag only reports; the supervisor acts."""
        rules = self._rules()
        now = time.monotonic()
        out: dict[str, dict] = {}
        with self._lock:
            deaf = self.bus_quiet_s(now) > BUS_GAP_S  # no other heartbeat at all: the router (or our link) is down
            for name, hb in sorted(self.heartbeats.items()):
                body = hb["body"]
                svc = self.services.get(name, {})
                alive = bool(svc.get("alive", False))
                rule = rules.get(name, NO_RULE)
                me = (name, body.get("pid")) == self.stall.ignore  # this process answers: not stalled
                reason = (self.stall.verdict(name, body.get("pid"), rule, svc.get("since_mono", hb["at"]), now)
                          if alive and not me else None)
                state = ("ok" if me else "down" if not alive else "unknown" if deaf
                         else "stalled" if reason is not None else "ok")
                out[name] = {"alive": alive, "heartbeat_age_s": round(now - hb["at"], 3), "seq": body.get("seq"),
                             "pid": body.get("pid"), "sent": dict(body.get("sent") or {}),
                             "received": dict(body.get("received") or {}),
                             "handled": dict(body.get("handled") or {}), "gauges": dict(body.get("gauges") or {}),
                             "links": body.get("links"),
                             "degraded": ({str(k)[:32]: str(v)[:200] for k, v in body["degraded"].items()}
                                          if isinstance(body.get("degraded"), dict) else {}),  # e.g. disk
                             "stalled": reason is not None, "stall_reason": reason, "state": state,
                             "rule": {"input": rule.input, "output": rule.output, "after_s": rule.after_s}}
        return out

    def bus_quiet_s(self, now: float) -> float:
        """Since the last heartbeat of any other service (0 before the first)."""
        at = self.stall.bus_at
        return now - at if math.isfinite(at) else 0.0

    def router_view(self) -> dict:
        """Whether the others can be heard: when none of their heartbeats arrives at once, the router
        (or this gateway's link to it) is what stalled, and every other service is 'unknown'."""
        quiet = self.bus_quiet_s(time.monotonic())
        if quiet <= BUS_GAP_S:
            return {"reachable": True, "quiet_s": round(quiet, 3), "reason": None}
        return {"reachable": False, "quiet_s": round(quiet, 3),
                "reason": f"no heartbeat from any other service for {quiet:.1f} s: the router (or this gateway's "
                          "link to it) is stalled or unreachable; the others' state is unknown"}

    def health(self) -> dict:
        """The /health body: liveliness of every service, versions, message and client counters."""
        acting = self.params_acting()  # takes the lock itself
        heartbeats = self.heartbeats_view()  # so does this
        link = self.router_view()
        with self._lock:
            services = {name: dict(s) for name, s in sorted(self.services.items())}
            return {
                "gateway": {"epoch": self.epoch, "uptime_s": time.time() - self.started, "robot": self.config.robot},
                "services": services,
                "alive": sorted(n for n, s in services.items() if s["alive"]),
                "params_version": self.params_version,
                "params_acting": acting,
                "map_version": self.map_version,
                "bad_messages": dict(self.node.bad_messages),
                "ws_clients": len(self.clients),
                "ws_dropped": self.ws_dropped,
                "heartbeats": heartbeats,
                "router": link,
                "stalled": sorted(n for n, h in heartbeats.items() if h["stalled"]) + ([] if link["reachable"]
                                                                                      else ["router"]),
            }

    async def request(self, key: str, kind: str, body: dict, timeout: float | None = None) -> dict | None:
        """The first reply to a Zenoh get (run in a thread), or None when nobody answered."""
        t = self.config.request_timeout_s if timeout is None else timeout
        replies = await asyncio.to_thread(self.node.get, key, kind, body, t)
        return replies[0] if replies else None

    def cached_points(self, version: Any, max_points: int) -> dict | None:
        return self.points_cache.get((version, max_points))

    def cache_points(self, version: Any, max_points: int, body: dict) -> None:
        if len(self.points_cache) > 8:
            self.points_cache.clear()
        self.points_cache[(version, max_points)] = body

    def add_client(self, q: asyncio.Queue[str]) -> None:
        """A WebSocket client's queue: fan_out fills it (dropping its oldest record when full)."""
        self.clients.add(q)

    def remove_client(self, q: asyncio.Queue[str]) -> None:
        self.clients.discard(q)

    # -- lifetime
    def start(self, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop
        self.node.open()
        k = self.keys
        self.node.watch_alive(self.on_alive)
        self.node.watch_health(self.on_health)
        if self.config.goals_file:
            self._saver.start()
        self.node.subscribe(k.ctrl_goal_status, "ctrl.goal_status", self.on_goal_status)
        self.node.subscribe(k.map_version, "map.version", self.on_map_version)
        # the monitor streams (about 20 Hz), not every state and telemetry record of the loop
        self.node.subscribe(k.ctrl_telemetry_slow, "ctrl.telemetry", self.on_telemetry)
        self.node.subscribe(k.sim_state_slow, "sim.state", self.on_sim_state)
        self.node.subscribe(k.plan_path, "plan.path", self.on_plan)
        self.node.subscribe(k.eig_directions, "eig.directions",
                            lambda b: self.fan_out("eig.directions", small_fields(b)))
        self.node.queryable(k.params, lambda _body: self.params_body(), reply_kind="params")
        if self.fleet is not None:
            self.fleet.start(self.node)
        self.publish_params()

    def stop(self) -> None:
        self.loop = None
        self._saver.stop()
        with contextlib.suppress(OSError, ValueError):
            self.save_goals()
        self.node.close()


def _decision_of(body: dict) -> dict[str, Any]:
    """A plan.path body's decision for the dashboard (issue 32 item 4: services/planner/looks.py):
    plan_kind (direct | look_then_pass | fallback, else None), its words, the viewpoint [3] or None,
    and the look's yaw while the robot is to hold there."""
    kind = body.get("plan_kind")
    vp = body.get("viewpoint")
    try:
        v = np.asarray(vp, dtype=np.float64) if vp is not None else None
    except (TypeError, ValueError):
        v = None
    look = body.get("look") if isinstance(body.get("look"), dict) else None
    yaw = look.get("yaw") if look is not None else None
    return {"plan_kind": kind if kind in ("direct", "look_then_pass", "fallback") else None,
            "decision": str(body.get("decision") or "")[:300],
            "viewpoint": v.tolist() if v is not None and v.shape == (3,) and np.isfinite(v).all() else None,
            "look_yaw": float(yaw) if isinstance(yaw, (int, float)) and not isinstance(yaw, bool)
            and math.isfinite(yaw) else None}
