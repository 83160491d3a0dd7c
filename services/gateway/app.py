"""The HTTP/WebSocket gateway: goals, parameters, health, map summary, telemetry.

Glue only. HTTP requests become Zenoh messages (shared.wire); Zenoh messages become
HTTP answers and WebSocket records. The gateway owns the parameter set: it keeps the
current `shared.params.Params` with a version, publishes {"version", "params",
"epoch"} on `keys.params` after each accepted change and again at 1 Hz (late joiners
sync), and answers gets on `keys.params` with the same body.

Threads: Zenoh callbacks run on Zenoh's threads; they touch shared state under
`self._lock` and reach asyncio only through `loop.call_soon_threadsafe`. Blocking Zenoh
gets from endpoints go through `asyncio.to_thread`.

Endpoints (mutating ones need `Authorization: Bearer <token>`):
    POST   /goals            {"position": [x, y, z], "heading"?: rad, "tolerance"?: m}
    GET    /goals, /goals/{id}
    DELETE /goals/{id}
    GET    /params           PATCH /params   {name: value, ...} (all or nothing)
    POST   /sim/{op}         op in reset | pause | resume
    GET    /health, /map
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
from dataclasses import dataclass
from typing import Annotated, Any, Literal

import numpy as np
from pathlib import Path

from fastapi import Depends, FastAPI, HTTPException, Query, Request, WebSocket
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, create_model

from shared.params import PARAM_SPECS, Params
from shared.wire.codec import GOAL_STATUSES
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode

log = logging.getLogger("splatpilot.gateway")

STATIC_DIR = Path(__file__).resolve().parent / "static"
RELAY_MAX_ARRAY = 64  # eig.directions relay: arrays with more values than this are left out

STRICT = ConfigDict(allow_inf_nan=False, strict=True, extra="forbid")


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
    request_timeout_s: float = 1.0  # Zenoh get timeout for goals, sim control, map
    params_publish_hz: float = 1.0
    sim_state_ws_hz: float = 10.0  # sim state records on /telemetry are decimated to this
    ws_queue: int = 256  # per-client backlog; the oldest record is dropped when full
    params_file: str | None = None  # persist accepted params (JSON) across restarts
    max_goals: int = 1000
    log_level: str = "info"


# ----------------------------------------------------------------------------- models


def _param_field(spec: Any) -> tuple[Any, Any]:
    kw: dict[str, Any] = {"default": None, "description": f"{spec.doc} [{spec.unit}]" if spec.unit else spec.doc}
    if spec.choices is not None and spec.kind is str:
        typ: Any = Literal[tuple(spec.choices)]  # type: ignore[valid-type]
    elif spec.choices is not None:  # a numeric choice: strict type first (Literal[1, 2] would take 1.0)
        choices = tuple(spec.choices)

        def one_of(value: Any, choices: tuple = choices) -> Any:
            if value not in choices:
                raise ValueError(f"expected one of {list(choices)}")
            return value

        typ = Annotated[spec.kind, AfterValidator(one_of)]
        kw["json_schema_extra"] = {"enum": list(choices)}
    else:
        typ = spec.kind
        if spec.lo is not None:
            kw["ge"] = spec.lo
        if spec.hi is not None:
            kw["le"] = spec.hi
    # default None and a non-optional type: a field may be left out, but an explicit null is an error
    return typ, Field(**kw)


ParamsPatch: type[BaseModel] = create_model(  # type: ignore[call-overload]
    "ParamsPatch",
    __config__=STRICT,
    __doc__="A partial parameter set; generated from shared.params.PARAM_SPECS.",
    **{spec.name: _param_field(spec) for spec in PARAM_SPECS},
)

Coordinate = Annotated[float, Field(ge=-1e6, le=1e6)]


class GoalIn(BaseModel):
    model_config = STRICT
    position: Annotated[list[Coordinate], Field(min_length=3, max_length=3, description="[x, y, z] m; a ground robot ignores z")]
    heading: float | None = Field(None, ge=-1e3, le=1e3, description="rad; None: any heading")
    tolerance: float = Field(0.2, gt=0.0, le=1e3, description="m")


# ----------------------------------------------------------------------------- helpers


def to_jsonable(obj: Any) -> Any:
    """Arrays to lists, numpy scalars to numbers, non-finite floats to None, bytes dropped."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items() if not isinstance(v, (bytes, bytearray, memoryview))}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind == "c":
            return to_jsonable(np.stack([obj.real, obj.imag], axis=-1).tolist())
        return to_jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return to_jsonable(obj.item())
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, (bytes, bytearray, memoryview)):
        return None
    return obj


def small_fields(body: dict, max_values: int = RELAY_MAX_ARRAY) -> dict:
    """`body` without its big arrays (masks, index lists): what a browser needs to draw."""
    out: dict = {}
    for k, v in body.items():
        if isinstance(v, np.ndarray) and v.size > max_values:
            continue
        if isinstance(v, (list, tuple)) and len(v) > max_values:
            continue
        out[k] = small_fields(v, max_values) if isinstance(v, dict) else v
    return out


def subsample_points(chunks: list[dict], n_total: int, max_points: int) -> dict:
    """Every `stride`-th splat of the chunked map (stride = ceil(n_total / max_points)),
    as flat lists sorted by height (a top-down view draws the highest last):
    {n, stride, xyz [3n] m, rgb [3n] 0..255, opacity [n], pos_var [n] | None}."""
    stride = max(1, math.ceil(n_total / max_points))
    parts: dict[str, list[np.ndarray]] = {"means": [], "sh_dc": [], "opacity_logits": [], "pos_var": []}
    has_var = True
    for c in chunks:
        start, n = int(c["start"]), len(c["means"])
        first = (-start) % stride  # global index start + first is a multiple of stride
        sel = slice(first, n, stride)
        for name in ("means", "sh_dc", "opacity_logits"):
            parts[name].append(np.asarray(c[name])[sel])
        if c.get("pos_var") is None:
            has_var = False
        else:
            parts["pos_var"].append(np.asarray(c["pos_var"])[sel])
    if not parts["means"]:
        return {"n": 0, "stride": stride, "xyz": [], "rgb": [], "opacity": [], "pos_var": None}
    means = np.concatenate(parts["means"]).astype(np.float64)
    order = np.argsort(means[:, 2], kind="stable")
    rgb = np.clip(0.5 + 0.28209479 * np.concatenate(parts["sh_dc"]).astype(np.float64), 0.0, 1.0)
    opacity = 1.0 / (1.0 + np.exp(-np.concatenate(parts["opacity_logits"]).astype(np.float64)))
    var = np.concatenate(parts["pos_var"]).astype(np.float64)[order] if has_var and parts["pos_var"] else None
    return {
        "n": int(len(means)), "stride": stride,
        "xyz": np.round(means[order], 4).reshape(-1).tolist(),
        "rgb": np.round(rgb[order] * 255).astype(int).reshape(-1).tolist(),
        "opacity": np.round(opacity[order], 3).tolist(),
        "pos_var": None if var is None else [float(f"{v:.4g}") for v in var],
    }


def _field_of(loc: tuple | list) -> str:
    parts = list(loc)
    if parts and parts[0] in ("body", "query", "path", "header", "cookie"):
        head = parts.pop(0)
        if not parts:
            return str(head)
    return ".".join(str(p) for p in parts)


def _error(status: int, field_name: str, message: str) -> JSONResponse:
    return JSONResponse(status_code=status, content={"detail": [{"field": field_name, "error": message}]})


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
        self.goals: collections.OrderedDict[str, dict] = collections.OrderedDict()
        self.services: dict[str, dict] = {}
        self.map_version: Any = None
        self.map_version_stamp: float | None = None
        self.loop: asyncio.AbstractEventLoop | None = None
        self.clients: set[asyncio.Queue[str]] = set()
        self.ws_dropped = 0
        self._last_sim_state = -math.inf
        self.points_cache: dict[tuple, dict] = {}  # (map version, max) -> /map/points body
        cfg = zenoh_config(listen=config.zenoh_listen, connect=config.zenoh_connect,
                           mode=config.zenoh_mode, config_file=config.zenoh_config_file)
        self.node = ServiceNode("gateway", self.keys, cfg, logger=log)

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
            self.services[service] = {"alive": alive, "since": time.time()}

    def on_goal_status(self, body: dict) -> None:
        gid, status = str(body["id"]), body["status"]
        if status not in GOAL_STATUSES:
            raise ValueError(f"goal {gid}: unknown status {status!r}")
        with self._lock:
            rec = self.goals.get(gid)
            if rec is None:  # a goal set by someone else, or before a gateway restart
                rec = self._new_goal(gid, None, None, None)
            rec.update(status=status, reason=body.get("reason"), updated=time.time())
        self.fan_out("ctrl.goal_status", body)

    def on_map_version(self, body: dict) -> None:
        with self._lock:
            self.map_version, self.map_version_stamp = body["version"], time.time()
        self.fan_out("map.version", body)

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

    # -- goals
    def _new_goal(self, gid: str, position: list[float] | None, heading: float | None, tolerance: float | None) -> dict:
        rec = {"id": gid, "status": "pending", "reason": None, "position": position, "heading": heading,
               "tolerance": tolerance, "created": time.time(), "updated": time.time()}
        self.goals[gid] = rec
        while len(self.goals) > self.config.max_goals:
            self.goals.popitem(last=False)
        return rec

    def goal(self, gid: str) -> dict | None:
        with self._lock:
            rec = self.goals.get(gid)
            return dict(rec) if rec is not None else None

    # -- lifetime
    def start(self, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop
        self.node.open()
        k = self.keys
        self.node.watch_alive(self.on_alive)
        self.node.subscribe(k.ctrl_goal_status, "ctrl.goal_status", self.on_goal_status)
        self.node.subscribe(k.map_version, "map.version", self.on_map_version)
        self.node.subscribe(k.ctrl_telemetry, "ctrl.telemetry", lambda b: self.fan_out("ctrl.telemetry", b))
        self.node.subscribe(k.sim_state, "sim.state", self.on_sim_state)
        self.node.subscribe(k.eig_directions, "eig.directions",
                            lambda b: self.fan_out("eig.directions", small_fields(b)))
        self.node.queryable(k.params, lambda _body: self.params_body(), reply_kind="params")
        self.publish_params()

    def stop(self) -> None:
        self.loop = None
        self.node.close()


# ----------------------------------------------------------------------------- app


def resolve_token(config: GatewayConfig) -> tuple[str, bool]:
    """(token, generated): the config's, else $SPLATPILOT_TOKEN, else a new random one."""
    token = config.token or os.environ.get("SPLATPILOT_TOKEN")
    if token:
        return token, False
    return secrets.token_urlsafe(24), True


def create_app(config: GatewayConfig, token: str) -> FastAPI:
    """The FastAPI app. Its lifespan opens the Zenoh session; the caller announces liveliness
    (`app.state.gateway.node.announce()`) once the server listens (main() does)."""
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
    async def lifespan(app: FastAPI):  # type: ignore[no-untyped-def]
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

    bearer = HTTPBearer(auto_error=False, description="the gateway token (printed at start when generated)")

    def require_token(cred: HTTPAuthorizationCredentials | None = Depends(bearer)) -> None:
        if cred is None or not secrets.compare_digest(cred.credentials.encode(), token.encode()):
            raise HTTPException(401, "missing or bad bearer token", headers={"WWW-Authenticate": "Bearer"})

    auth = [Depends(require_token)]

    @app.exception_handler(RequestValidationError)
    async def on_validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        # Our own handler: name the field, never echo the input (FastAPI's default echoes it
        # and turns a NaN input into a 500).
        detail = []
        for err in exc.errors():
            if err.get("type") == "json_invalid":
                detail.append({"field": "body", "error": "invalid JSON"})
            else:
                detail.append({"field": _field_of(err.get("loc", ())), "error": str(err.get("msg", "invalid"))})
        return JSONResponse(status_code=422, content={"detail": detail})

    async def ask(key: str, kind: str, body: dict, what: str) -> dict:
        replies = await asyncio.to_thread(gw.node.get, key, kind, body, config.request_timeout_s)
        if not replies:
            raise HTTPException(503, f"no {what} answered")
        return replies[0]

    # -- goals
    @app.post("/goals", status_code=201, dependencies=auth, summary="Set a goal (forwarded to the controller)")
    async def post_goal(goal: GoalIn) -> dict:
        gid = uuid.uuid4().hex[:12]
        with gw._lock:
            gw._new_goal(gid, list(goal.position), goal.heading, goal.tolerance)
        request = {"op": "set", "id": gid, "position": list(goal.position), "heading": goal.heading,
                   "tolerance": goal.tolerance}
        try:
            reply = await ask(gw.keys.ctrl_goal, "ctrl.goal", request, "controller")
        except HTTPException:
            with gw._lock:
                gw.goals.pop(gid, None)
            raise
        if not reply.get("ok", False):
            with gw._lock:
                gw.goals.pop(gid, None)
            raise HTTPException(409, f"controller refused the goal: {reply.get('error', 'no reason given')}")
        with gw._lock:
            rec = gw.goals.get(gid)
            if rec is not None and rec["status"] == "pending":  # a status message may have come first
                rec.update(status=reply.get("status", "active"), updated=time.time())
        return {"id": gid, "status": (gw.goal(gid) or {}).get("status", "active")}

    @app.get("/goals", summary="Known goals, oldest first")
    async def list_goals() -> list[dict]:
        with gw._lock:
            return [dict(r) for r in gw.goals.values()]

    @app.get("/goals/{goal_id}", summary="Status of one goal: active, reached, aborted or canceled")
    async def get_goal(goal_id: str) -> dict:
        rec = gw.goal(goal_id)
        if rec is None:
            raise HTTPException(404, f"unknown goal {goal_id!r}")
        return rec

    @app.delete("/goals/{goal_id}", dependencies=auth, summary="Cancel a goal")
    async def cancel_goal(goal_id: str) -> dict:
        if gw.goal(goal_id) is None:
            raise HTTPException(404, f"unknown goal {goal_id!r}")
        reply = await ask(gw.keys.ctrl_goal, "ctrl.goal", {"op": "cancel", "id": goal_id}, "controller")
        if not reply.get("ok", False):
            raise HTTPException(409, f"controller refused to cancel: {reply.get('error', 'no reason given')}")
        with gw._lock:
            rec = gw.goals.get(goal_id)
            if rec is not None and rec["status"] in ("pending", "active"):
                rec.update(status="canceled", reason=rec.get("reason") or "canceled by request", updated=time.time())
        return gw.goal(goal_id) or {"id": goal_id, "status": "canceled"}

    # -- parameters
    @app.get("/params", summary="The current parameter set and its version")
    async def get_params() -> dict:
        return gw.params_body()

    @app.patch("/params", dependencies=auth, summary="Change some parameters (all or nothing)")
    async def patch_params(patch: ParamsPatch) -> Any:  # type: ignore[valid-type]
        changes = patch.model_dump(exclude_unset=True)  # type: ignore[attr-defined]
        try:
            return gw.apply_params(changes)
        except ValueError as e:
            name, _, message = str(e).partition(": ")
            return _error(422, name if name in changes else "body", message or str(e))

    @app.get("/params/schema", summary="Every parameter: default, range, choices, unit, meaning")
    async def params_schema() -> list[dict]:
        return [{"name": s.name, "type": s.kind.__name__, "default": s.default, "min": s.lo, "max": s.hi,
                 "choices": list(s.choices) if s.choices else None, "unit": s.unit, "doc": s.doc}
                for s in PARAM_SPECS]

    # -- simulator control
    @app.post("/sim/{op}", dependencies=auth, summary="Reset, pause or resume the simulator")
    async def sim_control(op: Literal["reset", "pause", "resume"]) -> dict:
        reply = await ask(gw.keys.sim_control, "sim.control", {"op": op}, "simulator")
        if not reply.get("ok", False):
            raise HTTPException(409, f"simulator refused {op}: {reply.get('error', 'no reason given')}")
        return to_jsonable(reply)

    # -- health and map
    @app.get("/health", summary="Liveliness of every service and the versions seen")
    async def health() -> dict:
        with gw._lock:
            services = {name: dict(s) for name, s in sorted(gw.services.items())}
            body = {
                "gateway": {"epoch": gw.epoch, "uptime_s": time.time() - gw.started, "robot": config.robot},
                "services": services,
                "alive": sorted(n for n, s in services.items() if s["alive"]),
                "params_version": gw.params_version,
                "map_version": gw.map_version,
                "bad_messages": dict(gw.node.bad_messages),
                "ws_clients": len(gw.clients),
                "ws_dropped": gw.ws_dropped,
            }
        return to_jsonable(body)

    @app.get("/recorder", summary="The recorder's status: its .rrd path and, when served, the rerun live view URL")
    async def recorder_status() -> dict:
        """The recorder's recorder.status reply: {ok, path, received, logged, map_version,
        n_splats_logged, errors, web_url (null unless it serves the rerun web viewer: its
        --serve-web), grpc_url, web_error}. 503 when no recorder answers."""
        return to_jsonable(await ask(gw.keys.recorder_status, "recorder.status", {}, "recorder"))

    @app.get("/map", summary="Map summary from the map store")
    async def map_summary() -> dict:
        reply = await ask(gw.keys.map_query, "map.query", {"op": "summary"}, "map store")
        if not reply.get("ok", False):
            raise HTTPException(502, f"map store error: {reply.get('error', 'no reason given')}")
        return to_jsonable(reply)

    @app.get("/map/points", summary="A subsample of the map's splats (for plots): positions, colours, pos_var")
    async def map_points(max_points: int = Query(20000, alias="max", ge=1, le=200_000,
                                                 description="at most this many points")) -> dict:
        """Every ceil(n/max)-th splat, fetched from the map store by chunks (op "chunk") and
        cached per map version: {version, n_total, n, stride, bounds_min, bounds_max,
        has_pos_var, xyz [3n], rgb [3n] 0..255, opacity [n], pos_var [n] | null}."""
        summary = await ask(gw.keys.map_query, "map.query", {"op": "summary"}, "map store")
        if not summary.get("ok", False):
            raise HTTPException(502, f"map store error: {summary.get('error', 'no reason given')}")
        version, n_total = summary.get("version"), int(summary.get("n_splats", 0))
        cached = gw.points_cache.get((version, max_points))
        if cached is not None:
            return cached
        chunk_size = int(min(summary.get("max_chunk_size") or 50_000, 50_000))
        n_chunks = max(1, math.ceil(n_total / chunk_size))
        timeout = max(config.request_timeout_s, 5.0)
        chunks = []
        for k in range(n_chunks):
            replies = await asyncio.to_thread(gw.node.get, gw.keys.map_query, "map.query",
                                              {"op": "chunk", "k": k, "chunk_size": chunk_size}, timeout)
            if not replies:
                raise HTTPException(503, "no map store answered")
            c = replies[0]
            if not c.get("ok", False):
                raise HTTPException(502, f"map store error: {c.get('error', 'no reason given')}")
            if c.get("version") != version:
                raise HTTPException(503, "the map changed while it was fetched; try again")
            chunks.append(c)
        body = await asyncio.to_thread(subsample_points, chunks, n_total, max_points)
        body.update(version=version, n_total=n_total, has_pos_var=body["pos_var"] is not None,
                    bounds_min=to_jsonable(summary.get("bounds_min")), bounds_max=to_jsonable(summary.get("bounds_max")))
        if len(gw.points_cache) > 8:
            gw.points_cache.clear()
        gw.points_cache[(version, max_points)] = body
        return body

    # -- dashboard
    if STATIC_DIR.is_dir():
        app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")

    @app.get("/", include_in_schema=False)
    async def dashboard() -> FileResponse:
        index = STATIC_DIR / "index.html"
        if not index.is_file():
            raise HTTPException(404, "the dashboard is not installed (services/gateway/static/index.html)")
        return FileResponse(index, headers={"Cache-Control": "no-cache"})

    # -- telemetry
    @app.websocket("/telemetry")
    async def telemetry(ws: WebSocket) -> None:
        await ws.accept()
        queue: asyncio.Queue[str] = asyncio.Queue(maxsize=config.ws_queue)
        gw.clients.add(queue)

        async def pump() -> None:
            while True:
                await ws.send_text(await queue.get())

        async def drain() -> None:  # notices the client leaving (a send-only loop would not)
            while (await ws.receive())["type"] != "websocket.disconnect":
                pass

        tasks = [asyncio.create_task(pump()), asyncio.create_task(drain())]
        try:
            await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        finally:
            gw.clients.discard(queue)
            for t in tasks:
                t.cancel()
            for t in tasks:
                with contextlib.suppress(BaseException):
                    await t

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
