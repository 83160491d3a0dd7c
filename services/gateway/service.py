"""The HTTP/WebSocket gateway: goals, parameters, health, map summary, telemetry.

Glue only. HTTP requests become Zenoh messages (shared.wire); Zenoh messages become
HTTP answers and WebSocket records. The gateway owns the parameter set: it keeps the
current `shared.params.Params` with a version, publishes {"version", "params",
"epoch"} on `keys.params` after each accepted change and again at 1 Hz (late joiners
sync), and answers gets on `keys.params` with the same body.

Threads: Zenoh callbacks run on Zenoh's threads; they touch shared state under
`self._lock` and reach asyncio only through `loop.call_soon_threadsafe`. Blocking Zenoh
gets from endpoints go through `asyncio.to_thread`.

Layout: this file holds the configuration, the shared state (`Gateway`, whose public
methods are the endpoints' only way in) and `create_app`/`main`; the endpoints live in
FastAPI routers (routes_goals.py, routes_params.py, routes_status.py, routes_web.py),
the request models in models.py, the token check and error format in deps.py.

Endpoints (mutating ones need `Authorization: Bearer <token>`):
    POST   /goals            {"position": [x, y, z], "heading"?: rad, "tolerance"?: m}
    GET    /goals, /goals/{id}
    DELETE /goals/{id}
    GET    /params           PATCH /params   {name: value, ...} (all or nothing)
    POST   /sim/{op}         op in reset | pause | resume
    GET    /health, /map     /health: liveliness, and each service's heartbeat (health/<name>: its
                             age, counters, gauges, a stall flag; see Gateway.heartbeats)
    GET    /recorder         the recorder's status, with its rerun live view URL (web_url) when served
    GET    /map/points?max=20000   a subsample of the map's splats for plotting (see map_points)
    GET    /                 the operator dashboard (static files in services/gateway/static/)
    WS     /telemetry        JSON records {"topic": ..., "body": ...}; topics ctrl.telemetry,
                             ctrl.goal_status, sim.state (decimated), map.version, eig.directions
                             (small fields only: arrays over 64 values are left out)
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import json
import logging
import math
import os
import secrets
import signal
import tempfile
import threading
import time
import uuid
from collections.abc import AsyncIterator
from dataclasses import dataclass
from typing import Any

import numpy as np
from fastapi import FastAPI
from fastapi.exceptions import RequestValidationError
from fastapi.staticfiles import StaticFiles

from services.gateway.convert import small_fields, to_jsonable
from services.gateway.fleet import FleetView
from shared.params import Params
from shared.wire.codec import GOAL_STATUSES
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode
from shared.wire.stall import StallRule, StallWatch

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


# ----------------------------------------------------------------------------- state


class Gateway:
    """Everything the endpoints share. Zenoh callbacks and endpoints meet under `_lock`."""

    def __init__(self, config: GatewayConfig) -> None:
        self.config = config
        self.keys = Keys(config.robot, config.prefix)
        self.epoch = uuid.uuid4().hex[:8]
        self.started = time.time()
        self._lock = threading.Lock()
        self.params, self.params_version = self._load_params()
        self.goals: collections.OrderedDict[str, dict] = self._load_goals()
        self._goals_dirty = threading.Event()  # the table changed: the saver thread writes it
        self._saver: threading.Thread | None = None
        self._stopping = False
        self.heartbeats: dict[str, dict] = {}  # service -> its last heartbeat body and arrival time
        self.stall = StallWatch()  # heartbeats -> stall verdicts (shared/wire/stall.py, as the supervisor's)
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
        cfg = zenoh_config(listen=config.zenoh_listen, connect=config.zenoh_connect,
                           mode=config.zenoh_mode, config_file=config.zenoh_config_file)
        self.node = ServiceNode("gateway", self.keys, cfg, logger=log)
        self.fleet = FleetView(config.robots, config.prefix) if config.robots else None

    # -- parameters
    def _load_params(self) -> tuple[Params, int]:
        path = self.config.params_file
        if not path or not os.path.exists(path):
            return Params(), 1
        with open(path) as f:
            saved = json.load(f)
        try:
            params = Params().updated(**saved["params"])
            version = int(saved["version"])
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"params file {path!r} is invalid: {e}") from e
        log.info("gateway: loaded params version %d from %s", version, path)
        return params, version

    def _save_params(self, params: Params, version: int) -> None:
        path = self.config.params_file
        if not path:
            return
        directory = os.path.dirname(os.path.abspath(path))
        fd, tmp = tempfile.mkstemp(dir=directory, prefix=".params-", suffix=".json")
        try:
            with os.fdopen(fd, "w") as f:
                json.dump({"version": version, "params": params.as_dict()}, f, indent=1)
            os.replace(tmp, path)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise

    # -- the goal table on disk
    def _load_goals(self) -> collections.OrderedDict[str, dict]:
        """The goal table of goals_file (empty when there is none). A file that does not parse is
        moved aside (<file>.bad) with a warning: the table only reports goals; the controller owns
        the goal it pursues (its own goal.json) and re-sends its status every second."""
        goals: collections.OrderedDict[str, dict] = collections.OrderedDict()
        path = self.config.goals_file
        if not path or not os.path.exists(path):
            return goals
        try:
            with open(path) as f:
                saved = json.load(f)
            for rec in saved["goals"]:
                if not isinstance(rec, dict) or not isinstance(rec.get("id"), str) or \
                        rec.get("status") not in (*GOAL_STATUSES, "pending"):
                    raise ValueError(f"bad goal record {str(rec)[:200]}")
                goals[rec["id"]] = rec
        except (OSError, ValueError, KeyError, TypeError) as e:
            log.warning("gateway: goals file %s is unreadable (%s); moved to %s.bad, starting empty", path, e, path)
            with contextlib.suppress(OSError):
                os.replace(path, path + ".bad")
            return collections.OrderedDict()
        log.info("gateway: loaded %d goals from %s", len(goals), path)
        return goals

    def save_goals(self) -> None:
        """Write the goal table to goals_file atomically (temp file, fsync, rename)."""
        path = self.config.goals_file
        if not path:
            return
        with self._lock:
            text = json.dumps({"saved": time.time(), "goals": list(self.goals.values())}, allow_nan=False)
        directory = os.path.dirname(os.path.abspath(path))
        fd, tmp = tempfile.mkstemp(dir=directory, prefix=".goals-", suffix=".json")
        try:
            with os.fdopen(fd, "w") as f:
                f.write(text)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise

    def _save_loop(self) -> None:
        """Write the table when it changed, at most every 0.2 s (a kill -9 loses at most that)."""
        while not self._stopping:
            self._goals_dirty.wait(1.0)
            if not self._goals_dirty.is_set():
                continue
            self._goals_dirty.clear()
            try:
                self.save_goals()
            except (OSError, ValueError) as e:
                log.warning("gateway: could not save the goals: %s", e)
            time.sleep(0.2)  # a rate limit, not a wait for a peer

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
            self._save_params(new, version)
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
            self._goals_dirty.set()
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
               "map_version": body.get("map_version"), "points": keep.tolist(), "received": time.time()}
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
        self._goals_dirty.set()

    def drop_goal(self, gid: str) -> None:
        """Forget a goal that the controller never took."""
        with self._lock:
            self.goals.pop(gid, None)
        self._goals_dirty.set()

    def goal_accepted(self, gid: str, status: str, reason: str = "") -> None:
        """The controller took the goal; a status message may have come first (then it wins)."""
        with self._lock:
            rec = self.goals.get(gid)
            if rec is not None and rec["status"] in ("pending", "planning"):
                rec.update(status=status, updated=time.time())
                if reason:
                    rec["reason"] = reason
        self._goals_dirty.set()

    def goal_canceled(self, gid: str) -> None:
        """The controller canceled the goal at our request."""
        with self._lock:
            rec = self.goals.get(gid)
            if rec is not None and rec["status"] in ("pending", "active"):
                rec.update(status="canceled", reason=rec.get("reason") or "canceled by request", updated=time.time())
        self._goals_dirty.set()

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
        heartbeat_age_s, seq, pid, sent/received/handled counters, gauges, and a stall flag with its
        reason: the verdict of shared/wire/stall.py's StallWatch under the graph's rule (STALL_RULES;
        without one, only a heartbeat missing for HEARTBEAT_STALE_S), the supervisor's own logic,
        while its token is held. The flag only reports; the supervisor acts."""
        rules = self._rules()
        now = time.monotonic()
        out: dict[str, dict] = {}
        with self._lock:
            for name, hb in sorted(self.heartbeats.items()):
                body = hb["body"]
                svc = self.services.get(name, {})
                alive = bool(svc.get("alive", False))
                rule = rules.get(name, NO_RULE)
                reason = (self.stall.verdict(name, body.get("pid"), rule, svc.get("since_mono", hb["at"]), now)
                          if alive else None)
                out[name] = {"alive": alive, "heartbeat_age_s": round(now - hb["at"], 3), "seq": body.get("seq"),
                             "pid": body.get("pid"), "sent": dict(body.get("sent") or {}),
                             "received": dict(body.get("received") or {}),
                             "handled": dict(body.get("handled") or {}), "gauges": dict(body.get("gauges") or {}),
                             "links": body.get("links"),
                             "stalled": reason is not None, "stall_reason": reason,
                             "rule": {"input": rule.input, "output": rule.output, "after_s": rule.after_s}}
        return out

    def health(self) -> dict:
        """The /health body: liveliness of every service, versions, message and client counters."""
        acting = self.params_acting()  # takes the lock itself
        heartbeats = self.heartbeats_view()  # so does this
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
                "stalled": sorted(n for n, h in heartbeats.items() if h["stalled"]),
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
        if self.config.goals_file and self._saver is None:
            self._saver = threading.Thread(target=self._save_loop, daemon=True, name="goals-saver")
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
        self._stopping = True
        if self._saver is not None:
            self._goals_dirty.set()
            self._saver.join(2.0)
            self._saver = None
        with contextlib.suppress(OSError, ValueError):
            self.save_goals()
        self.node.close()


# ----------------------------------------------------------------------------- app


def resolve_token(config: GatewayConfig) -> tuple[str, bool]:
    """(token, generated): the config's, else $SPLATPILOT_TOKEN, else a new random one."""
    token = config.token or os.environ.get("SPLATPILOT_TOKEN")
    if token:
        return token, False
    return secrets.token_urlsafe(24), True


def create_app(config: GatewayConfig, token: str) -> FastAPI:
    """The FastAPI app: the Gateway state (app.state.gateway) and the routers of
    routes_goals, routes_params, routes_status and routes_web. Its lifespan opens the Zenoh
    session; the caller announces liveliness (`app.state.gateway.node.announce()`) once the
    server listens (main() does)."""
    from services.gateway import (  # they import Gateway
        routes_fleet,
        routes_goals,
        routes_params,
        routes_status,
        routes_web,
    )
    from services.gateway.deps import on_validation_error

    gw = Gateway(config)

    async def republish() -> None:
        period = 1.0 / config.params_publish_hz
        while True:
            await asyncio.sleep(period)  # a rate, not a wait for a peer
            try:
                gw.publish_params()
            except Exception:
                log.exception("gateway: params re-publish failed")

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        await asyncio.to_thread(gw.start, asyncio.get_running_loop())
        task = asyncio.create_task(republish())
        try:
            yield
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
            await asyncio.to_thread(gw.stop)

    app = FastAPI(title="splatpilot gateway", version="1", lifespan=lifespan,
                  description="Goals, parameters, health and telemetry of one splatpilot robot.")
    app.state.gateway = gw
    app.state.token = token
    app.add_exception_handler(RequestValidationError, on_validation_error)
    from services.gateway.openapi import gateway_openapi

    app.openapi = lambda: gateway_openapi(app)  # type: ignore[method-assign]  # the error bodies it sends
    for module in (routes_goals, routes_params, routes_status, routes_web, routes_fleet):
        app.include_router(module.router)
    if routes_web.STATIC_DIR.is_dir():
        app.mount("/static", StaticFiles(directory=routes_web.STATIC_DIR), name="static")
    return app


def main(config: GatewayConfig) -> int:
    """Run the gateway until SIGINT/SIGTERM."""
    import uvicorn

    token, generated = resolve_token(config)
    if generated:
        print(f"gateway: no token configured; generated token: {token}", flush=True)
    app = create_app(config, token)

    class Server(uvicorn.Server):
        async def startup(self, sockets: Any = None) -> None:
            await super().startup(sockets)
            if not self.started:
                return
            port = config.port
            with contextlib.suppress(Exception):
                port = self.servers[0].sockets[0].getsockname()[1]
            app.state.gateway.node.announce()  # alive once HTTP is served
            print(f"gateway: listening on http://{config.host}:{port}", flush=True)

    server = Server(uvicorn.Config(app, host=config.host, port=config.port, log_level=config.log_level,
                                   lifespan="on"))
    # uvicorn handles SIGINT/SIGTERM (graceful shutdown) and then re-raises the signal to the
    # handler that was installed before it: a no-op here, so a requested stop exits 0.
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: None)
    server.run()
    return 0 if server.started else 1
