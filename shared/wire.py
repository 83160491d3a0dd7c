"""The wire: message envelope, key expressions, Zenoh config, and a small service node.

This is the only library module that touches Zenoh. Everything a process puts on the
wire goes through `encode` and everything it takes off goes through `decode`:

    envelope = {"v": SCHEMA_VERSION, "kind": "<kind>", "body": {...}}     (msgpack map)

Numpy arrays anywhere inside `body` travel as

    {"__nd__": True, "dtype": "<f4", "shape": [N, 3], "data": <raw C-order bytes>}

and come back as read-only `np.frombuffer` views (no copy). Only numeric dtypes
(bool, signed/unsigned integers, floats, complex) are allowed. Numpy scalars become
plain Python numbers. The key "__nd__" is reserved inside bodies.

Every malformed payload (not msgpack, not an envelope, wrong schema version, wrong
kind, a bad array, a known kind missing a required field) raises `WireError`, a
`ValueError`; `ServiceNode` catches it, counts it per key and logs a warning, so a
bad message never reaches a callback nor raises into Zenoh.

Topology (see deploy/README.md and docs/wire.md): one Zenoh router process
(`python -m services.router`, started by the supervisor) listens on
tcp/127.0.0.1:<port>; every service opens its session in *client* mode connected to
it. Multicast scouting and gossip are off, so nothing leaves loopback unless a
config file says so.
"""

from __future__ import annotations

import collections
import json
import logging
import math
import os
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable

import msgpack
import numpy as np
import zenoh

__all__ = [
    "SCHEMA_VERSION",
    "KINDS",
    "GOAL_STATUSES",
    "iter_arrays",
    "ERROR_KIND",
    "REPLY_KIND",
    "WireError",
    "encode",
    "decode",
    "decode_message",
    "Keys",
    "zenoh_config",
    "ServiceNode",
    "stop_on_signals",
    "retry_until_ready",
    "ENV_CONFIG",
    "ENV_CONNECT",
    "ENV_LISTEN",
    "ENV_MODE",
]

log = logging.getLogger("splatpilot.wire")

SCHEMA_VERSION = 1

# Generic reply kinds of queryables: a success reply is {"ok": True, ...}; a failure
# reply (the handler raised, or the request was malformed) is {"ok": False, "error": str}.
REPLY_KIND = "reply"
ERROR_KIND = "error"

# Known message kinds -> fields a body must carry (decode checks their presence; extra
# fields are allowed, so a producer may add fields without breaking consumers).
# Unknown kinds are accepted with no field check. docs/wire.md documents every field.
KINDS: dict[str, tuple[str, ...]] = {
    # simulator
    "sim.state": ("stamp", "seq", "x"),
    "sim.collision": ("stamp", "position"),
    "sim.control": ("op",),  # query: reset | pause | resume
    "sim.observation": ("stamp", "pose"),
    # safety
    "safety.terms": ("stamp", "map_version"),
    "safety.risk_query": ("points",),  # query: points[K,3] -> r_min[K]
    "safety.risk": ("r_min", "map_version"),
    # controller
    "ctrl.cmd": ("stamp", "u"),
    "ctrl.telemetry": ("stamp",),
    "ctrl.goal": ("op", "id"),  # query: set | cancel
    "ctrl.goal_status": ("id", "status"),
    # parameters (owned by the gateway)
    "params": ("version", "params"),
    "params.get": (),  # query with an empty body -> "params"
    # map store
    "map.version": ("version",),
    "map.query": ("op",),  # query: summary | whole | region | chunk
    "map.update": ("op",),  # query: apply an update -> reply ok / error
    # perception
    "eig.directions": ("stamp", "map_version"),
    # recorder
    "recorder.status": (),  # query with an empty body -> {path, received, logged, map_version}
    # replies
    REPLY_KIND: ("ok",),
    ERROR_KIND: ("ok", "error"),
}

GOAL_STATUSES = ("active", "reached", "aborted", "canceled")

ENV_CONFIG = "SPLATPILOT_ZENOH_CONFIG"
ENV_CONNECT = "SPLATPILOT_ZENOH_CONNECT"
ENV_LISTEN = "SPLATPILOT_ZENOH_LISTEN"
ENV_MODE = "SPLATPILOT_ZENOH_MODE"


class WireError(ValueError):
    """A payload that is not a valid splatpilot message (or a body that cannot be sent)."""


# ---------------------------------------------------------------------------- encoding

_ND = "__nd__"
_ALLOWED_DTYPE_KINDS = frozenset("biufc")  # bool, int, uint, float, complex


def _check_dtype(dtype: np.dtype, where: str) -> None:
    if dtype.kind not in _ALLOWED_DTYPE_KINDS or dtype.fields is not None or dtype.subdtype is not None:
        raise WireError(f"{where}: dtype {dtype.str!r} is not allowed (numeric dtypes only)")


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        _check_dtype(obj.dtype, "encode")
        arr = obj if obj.flags.c_contiguous else np.array(obj, order="C")  # (ascontiguousarray makes 0-d 1-d)
        return {_ND: True, "dtype": arr.dtype.str, "shape": list(arr.shape), "data": memoryview(arr.reshape(-1).view(np.uint8))}
    if isinstance(obj, (np.bool_, np.integer, np.floating)):
        return obj.item()
    if isinstance(obj, np.generic):  # complex, datetime, object, ... scalars (complex arrays are fine)
        raise WireError(f"encode: numpy scalar of dtype {obj.dtype.str!r} cannot be sent; wrap it in an array")
    if isinstance(obj, (set, frozenset)):
        return list(obj)
    raise WireError(f"encode: cannot encode an object of type {type(obj).__name__}")


def encode(kind: str, body: dict) -> bytes:
    """Pack `body` as a message of `kind` (numpy arrays and scalars allowed anywhere)."""
    if not isinstance(kind, str) or not kind:
        raise WireError(f"encode: kind must be a non-empty string, got {kind!r}")
    if not isinstance(body, dict):
        raise WireError(f"encode: body must be a dict, got {type(body).__name__}")
    try:
        return msgpack.packb({"v": SCHEMA_VERSION, "kind": kind, "body": body}, default=_default, use_bin_type=True)
    except WireError:
        raise
    except (TypeError, ValueError, OverflowError) as e:
        raise WireError(f"encode: cannot encode body of kind {kind!r}: {e}") from e


def _object_hook(obj: dict) -> Any:
    if _ND not in obj:
        return obj
    if obj.get(_ND) is not True or set(obj) != {_ND, "dtype", "shape", "data"}:
        raise WireError("bad array: an array map needs exactly __nd__=True, dtype, shape, data")
    dtype_s, shape, data = obj["dtype"], obj["shape"], obj["data"]
    if not isinstance(dtype_s, str):
        raise WireError(f"bad array: dtype must be a string, got {type(dtype_s).__name__}")
    try:
        dtype = np.dtype(dtype_s)
    except TypeError as e:
        raise WireError(f"bad array: unknown dtype {dtype_s!r}") from e
    _check_dtype(dtype, "bad array")
    if not isinstance(shape, list) or not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape):
        raise WireError(f"bad array: shape must be a list of non-negative integers, got {shape!r}")
    if not isinstance(data, bytes):
        raise WireError(f"bad array: data must be bytes, got {type(data).__name__}")
    count = math.prod(shape)
    if count * dtype.itemsize != len(data):
        raise WireError(
            f"bad array: shape {shape} of {dtype.str} needs {count * dtype.itemsize} bytes, got {len(data)}"
        )
    return np.frombuffer(data, dtype=dtype, count=count).reshape(tuple(shape))


def decode(payload: bytes | bytearray | memoryview, expect_kind: str | None = None) -> dict:
    """Unpack a message; return its body. Raise WireError naming what is wrong.

    With `expect_kind`, a message of another kind is an error. A known kind (see KINDS)
    must carry its required fields.
    """
    kind, body = decode_message(payload)
    if expect_kind is not None and kind != expect_kind:
        raise WireError(f"wrong kind: expected {expect_kind!r}, got {kind!r}")
    return body


def decode_message(payload: bytes | bytearray | memoryview) -> tuple[str, dict]:
    """Unpack a message of any kind; return (kind, body). Raise WireError if malformed."""
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise WireError(f"payload must be bytes, got {type(payload).__name__}")
    try:
        msg = msgpack.unpackb(payload, raw=False, object_hook=_object_hook, strict_map_key=True)
    except WireError:
        raise
    except Exception as e:  # msgpack raises several types (ExtraData, FormatError, ValueError, ...)
        raise WireError(f"malformed payload ({len(payload)} bytes): not a msgpack message: {type(e).__name__}: {e}") from e
    if not isinstance(msg, dict) or not {"v", "kind", "body"} <= set(msg):
        raise WireError("malformed payload: not an envelope {v, kind, body}")
    v = msg["v"]
    if isinstance(v, bool) or not isinstance(v, int):
        raise WireError(f"malformed payload: schema version must be an integer, got {type(v).__name__}")
    if v != SCHEMA_VERSION:
        raise WireError(f"schema version {v} is not supported (this build speaks {SCHEMA_VERSION})")
    kind, body = msg["kind"], msg["body"]
    if not isinstance(kind, str) or not kind:
        raise WireError("malformed payload: kind must be a non-empty string")
    if not isinstance(body, dict):
        raise WireError(f"malformed payload: body of {kind!r} must be a map, got {type(body).__name__}")
    required = KINDS.get(kind)
    if required:
        missing = [f for f in required if f not in body]
        if missing:
            raise WireError(f"{kind}: missing field(s) {missing}")
    return kind, body


# ---------------------------------------------------------------------------- keys

_BAD_CHARS = ("/", "*", "$", "#", "?")


def _check_chunk(what: str, value: str) -> None:
    if not isinstance(value, str) or not value:
        raise ValueError(f"{what}: expected a non-empty string, got {value!r}")
    bad = [c for c in _BAD_CHARS if c in value]
    if bad:
        raise ValueError(f"{what}: {value!r} must not contain {bad[0]!r}")
    if value.startswith("@"):
        raise ValueError(f"{what}: {value!r} must not start with '@'")
    if value != value.strip() or any(c.isspace() for c in value):
        raise ValueError(f"{what}: {value!r} must not contain whitespace")


@dataclass(frozen=True)
class Keys:
    """Every key expression of one robot, under `<prefix>/<robot_id>/`."""

    robot_id: str = "r0"
    prefix: str = "splatpilot"
    root: str = field(init=False)
    sim_state: str = field(init=False)
    sim_collision: str = field(init=False)
    sim_control: str = field(init=False)
    sim_observation: str = field(init=False)
    safety_terms: str = field(init=False)
    safety_risk: str = field(init=False)
    ctrl_cmd: str = field(init=False)
    ctrl_telemetry: str = field(init=False)
    ctrl_goal: str = field(init=False)
    ctrl_goal_status: str = field(init=False)
    params: str = field(init=False)
    map_version: str = field(init=False)
    map_query: str = field(init=False)
    map_update: str = field(init=False)
    eig_directions: str = field(init=False)
    recorder_status: str = field(init=False)
    alive_all: str = field(init=False)

    # attribute -> relative key (the key table of docs/wire.md)
    RELATIVE = {
        "sim_state": "sim/state",
        "sim_collision": "sim/collision",
        "sim_control": "sim/control",
        "sim_observation": "sim/observation",
        "safety_terms": "safety/terms",
        "safety_risk": "safety/risk",
        "ctrl_cmd": "ctrl/cmd",
        "ctrl_telemetry": "ctrl/telemetry",
        "ctrl_goal": "ctrl/goal",
        "ctrl_goal_status": "ctrl/goal_status",
        "params": "params",
        "map_version": "map/version",
        "map_query": "map/query",
        "map_update": "map/update",
        "eig_directions": "eig/directions",
        "recorder_status": "recorder/status",
        "alive_all": "alive/*",
    }

    def __post_init__(self) -> None:
        _check_chunk("prefix", self.prefix)
        _check_chunk("robot_id", self.robot_id)
        root = f"{self.prefix}/{self.robot_id}"
        object.__setattr__(self, "root", root)
        for attr, rel in self.RELATIVE.items():
            object.__setattr__(self, attr, f"{root}/{rel}")

    def alive(self, service: str) -> str:
        """Liveliness token key of one service: `<prefix>/<robot>/alive/<service>`."""
        _check_chunk("service", service)
        return f"{self.root}/alive/{service}"

    def service_of(self, alive_key: str) -> str | None:
        """The service name of a liveliness key, or None if it is not one of ours."""
        head = f"{self.root}/alive/"
        key = str(alive_key)
        if not key.startswith(head) or "/" in key[len(head):]:
            return None
        return key[len(head):] or None

    def as_dict(self) -> dict[str, str]:
        return {attr: getattr(self, attr) for attr in self.RELATIVE}


# ---------------------------------------------------------------------------- config


def _env_list(name: str) -> list[str] | None:
    raw = os.environ.get(name)
    if raw is None or not raw.strip():
        return None
    return [e.strip() for e in raw.split(",") if e.strip()]


def zenoh_config(
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    mode: str | None = None,
    config_file: str | None = None,
    *,
    lease_ms: int | None = None,
    connect_timeout_ms: int = 10_000,
) -> zenoh.Config:
    """The one Zenoh config builder of every splatpilot process.

    Precedence, highest first: the environment (SPLATPILOT_ZENOH_CONNECT / _LISTEN:
    comma-separated endpoints), the arguments, the config file (`config_file`, or
    SPLATPILOT_ZENOH_CONFIG which replaces it), built-in defaults. The mode is the
    argument, else SPLATPILOT_ZENOH_MODE, else the file's, else the default below.

    Without a file the defaults are loopback-only: multicast scouting and gossip off,
    a client waits up to `connect_timeout_ms` for its router and retries (50 ms
    doubling to 1 s), and reconnects by itself if the router restarts. `mode` None
    means "client" when only `connect` is given, else "peer"; the router process
    passes mode="router". `lease_ms` lowers how long a hung (not killed) peer keeps
    its liveliness token (Zenoh's default is 10 s).
    """
    path = os.environ.get(ENV_CONFIG) or config_file
    if path:
        try:
            cfg = zenoh.Config.from_file(path)
        except Exception as e:  # zenoh raises ZError with the parser's message
            raise ValueError(f"zenoh config file {path!r}: {e}") from e
    else:
        cfg = zenoh.Config()
        cfg.insert_json5("scouting/multicast/enabled", "false")
        cfg.insert_json5("scouting/gossip/enabled", "false")
        cfg.insert_json5("connect/timeout_ms", json.dumps({"router": -1, "peer": -1, "client": connect_timeout_ms}))
        cfg.insert_json5(
            "connect/retry",
            json.dumps({"period_init_ms": 50, "period_max_ms": 1000, "period_increase_factor": 2}),
        )
    connect = _env_list(ENV_CONNECT) or connect
    listen = _env_list(ENV_LISTEN) or listen
    if mode is None:
        mode = os.environ.get(ENV_MODE) or None
    if connect is not None:
        cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen is not None:
        cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if mode is None and not path:
        mode = "client" if connect and not listen else "peer"
    if mode is not None:
        if mode not in ("peer", "client", "router"):
            raise ValueError(f"mode: expected 'peer', 'client' or 'router', got {mode!r}")
        cfg.insert_json5("mode", json.dumps(mode))
    if lease_ms is not None:
        cfg.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
    return cfg


# ---------------------------------------------------------------------------- node


def _payload_bytes(zbytes: Any) -> bytes:
    return zbytes.to_bytes() if hasattr(zbytes, "to_bytes") else bytes(zbytes)


class ServiceNode:
    """One Zenoh session of one service, with its liveliness token (context manager).

        with ServiceNode("safety", Keys("r0"), zenoh_config(connect=[ep])) as node:
            node.subscribe(node.keys.sim_state, "sim.state", on_state)
            node.announce()            # alive once the subscriptions are in place
            ...

    Callbacks run on Zenoh's threads. A malformed message is counted in
    `bad_messages[key]` and logged (rate-limited), a callback that raises is counted
    in `callback_errors[key]` and logged with its traceback; neither reaches Zenoh.
    """

    def __init__(
        self,
        name: str,
        keys: Keys | None = None,
        config: zenoh.Config | None = None,
        *,
        announce: bool = False,
        logger: logging.Logger | None = None,
    ) -> None:
        self.name = name
        self.keys = keys if keys is not None else Keys()
        self.keys.alive(name)  # validates the name
        self._config = config if config is not None else zenoh_config()
        self._announce_on_open = announce
        self.log = logger or logging.getLogger(f"splatpilot.{name}")
        self.session: zenoh.Session | None = None
        self.bad_messages: collections.Counter[str] = collections.Counter()
        self.callback_errors: collections.Counter[str] = collections.Counter()
        self._lock = threading.Lock()
        self._last_warn: dict[str, float] = {}
        self._entities: list[Any] = []
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._token: zenoh.LivelinessToken | None = None
        self._alive: set[str] = set()
        self._watching = False

    # -- lifetime
    def open(self) -> "ServiceNode":
        if self.session is None:
            self.session = zenoh.open(self._config)
            if self._announce_on_open:
                self.announce()
        return self

    def __enter__(self) -> "ServiceNode":
        return self.open()

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        session, self.session = self.session, None
        if session is None:
            return
        try:
            session.close()  # undeclares every entity and the token
        finally:
            self._entities.clear()
            self._publishers.clear()
            self._token = None
            self._watching = False
            self._alive.clear()

    def _s(self) -> zenoh.Session:
        if self.session is None:
            raise RuntimeError(f"ServiceNode {self.name!r} is not open")
        return self.session

    def announce(self) -> None:
        """Declare the liveliness token `alive/<name>` (idempotent)."""
        if self._token is None:
            self._token = self._s().liveliness().declare_token(self.keys.alive(self.name))

    @property
    def announced(self) -> bool:
        return self._token is not None

    # -- error accounting
    def _bad(self, key: str, err: Exception) -> None:
        with self._lock:
            self.bad_messages[key] += 1
            n = self.bad_messages[key]
            now = time.monotonic()
            warn = now - self._last_warn.get(key, -math.inf) >= 1.0
            if warn:
                self._last_warn[key] = now
        if warn:
            self.log.warning("%s: dropped malformed message on %s (%d so far): %s", self.name, key, n, err)

    def _callback_failed(self, key: str) -> None:
        with self._lock:
            self.callback_errors[key] += 1
        self.log.exception("%s: callback for %s raised", self.name, key)

    # -- pub/sub
    def subscribe(self, key: str, kind: str | None, callback: Callable[[dict], None]) -> zenoh.Subscriber:
        """Call `callback(body)` for each valid message of `kind` (None: any kind) on `key`."""

        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind != zenoh.SampleKind.PUT:
                return
            try:
                body = decode(_payload_bytes(sample.payload), kind)
            except WireError as e:
                self._bad(key, e)
                return
            try:
                callback(body)
            except Exception:
                self._callback_failed(key)

        sub = self._s().declare_subscriber(key, on_sample)
        self._entities.append(sub)
        return sub

    def publish(self, key: str, kind: str, body: dict, *, express: bool = False) -> None:
        """Encode and put one message on `key` (a publisher per key is declared once)."""
        payload = encode(kind, body)
        pub = self._publishers.get(key)
        if pub is None:
            pub = self._s().declare_publisher(key, express=express)
            self._publishers[key] = pub
        pub.put(payload)

    def watch_alive(self, callback: Callable[[str, bool], None], *, history: bool = True) -> zenoh.Subscriber:
        """Call `callback(service, alive)` as liveliness tokens under `alive/*` come and go."""

        def on_token(sample: zenoh.Sample) -> None:
            service = self.keys.service_of(str(sample.key_expr))
            if service is None:
                return
            up = sample.kind == zenoh.SampleKind.PUT
            with self._lock:
                (self._alive.add if up else self._alive.discard)(service)
            try:
                callback(service, sample.kind == zenoh.SampleKind.PUT)
            except Exception:
                self._callback_failed(self.keys.alive_all)

        sub = self._s().liveliness().declare_subscriber(self.keys.alive_all, on_token, history=history)
        self._entities.append(sub)
        self._watching = True
        return sub

    def alive_services(self, timeout: float = 1.0) -> set[str]:
        """The services whose liveliness token is present now.

        After `watch_alive` this is the set the watcher tracks. Otherwise it is a blocking
        liveliness get, which can come back empty for a moment while the router updates
        its routes (seen with zenoh 1.10.2 right after a token appeared): poll it with a
        deadline, or prefer `watch_alive`.
        """
        if self._watching:
            with self._lock:
                return set(self._alive)
        names = set()
        for reply in self._s().liveliness().get(self.keys.alive_all, timeout=timeout):
            if reply.ok is not None:
                service = self.keys.service_of(str(reply.ok.key_expr))
                if service:
                    names.add(service)
        return names

    # -- queries
    def queryable(
        self,
        key: str,
        handler: Callable[[dict], dict],
        *,
        kind: str | None = None,
        reply_kind: str = REPLY_KIND,
    ) -> zenoh.Queryable:
        """Answer gets on `key`: `handler(request_body) -> reply_body`.

        The reply goes out as `reply_kind` with "ok": True added unless the handler set
        "ok". A malformed request (counted in bad_messages) or a handler that raises is
        answered with an ERROR_KIND reply {"ok": False, "error": "..."}.
        """

        def on_query(query: zenoh.Query) -> None:
            try:
                payload = query.payload
                try:
                    body = decode(_payload_bytes(payload), kind) if payload is not None else None
                    if body is None:
                        if kind is not None and KINDS.get(kind):
                            raise WireError(f"{kind}: empty request")
                        body = {}
                except WireError as e:
                    self._bad(key, e)
                    query.reply(key, encode(ERROR_KIND, {"ok": False, "error": f"malformed request: {e}"}))
                    return
                try:
                    result = handler(body)
                    if not isinstance(result, dict):
                        raise TypeError(f"handler returned {type(result).__name__}, expected dict")
                    reply = encode(reply_kind, result if "ok" in result else {"ok": True, **result})
                except Exception as e:
                    self._callback_failed(key)
                    reply = encode(ERROR_KIND, {"ok": False, "error": f"{type(e).__name__}: {e}"})
                query.reply(key, reply)
            except Exception:
                self._callback_failed(key)
            finally:
                # Finalise now: an exception's traceback would otherwise keep the query alive
                # until the cycle collector runs, and the getter would wait for its timeout.
                query.drop()

        q = self._s().declare_queryable(key, on_query)
        self._entities.append(q)
        return q

    def get(
        self,
        key: str,
        kind: str,
        body: dict,
        timeout: float = 1.0,
        *,
        reply_kind: str | None = None,
    ) -> list[dict]:
        """Send a query and return the decoded reply bodies (blocking, up to `timeout` s).

        An empty list means no queryable answered (in time). A queryable's error reply
        comes back as {"ok": False, "error": ...}; malformed replies (or, with
        `reply_kind`, replies of another kind) are counted in bad_messages[key] and left
        out, and so are Zenoh-level errors such as a timeout (logged).
        """
        out: list[dict] = []
        replies = self._s().get(key, payload=encode(kind, body), timeout=timeout)
        for reply in replies:
            sample = reply.ok
            if sample is None:  # a Zenoh-level error (e.g. "Timeout"); our queryables never reply_err
                err = reply.err
                text = _payload_bytes(err.payload).decode("utf-8", "replace") if err is not None else "?"
                self.log.warning("%s: get on %s: %s", self.name, key, text)
                continue
            try:
                got_kind, reply_body = decode_message(_payload_bytes(sample.payload))
                if reply_kind is not None and got_kind not in (reply_kind, ERROR_KIND):
                    raise WireError(f"wrong kind: expected {reply_kind!r}, got {got_kind!r}")
            except WireError as e:
                self._bad(key, e)
                continue
            out.append(reply_body)
        return out


def stop_on_signals(stop: threading.Event | None = None) -> threading.Event:
    """The stop event of a service's main(): SIGINT/SIGTERM set it when run as the main thread
    (tests that call main() in a thread pass their own event and no handler is installed)."""
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        import signal
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    return stop


def retry_until_ready(fn: Callable[[], Any], timeout_s: float, stop: threading.Event, what: str,
                      logger: logging.Logger) -> Any:
    """Call `fn` until it succeeds (a peer such as the map store may still be loading),
    waiting 0.5 s between tries; re-raise its error after `timeout_s` or once `stop` is set."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return fn()
        except Exception as e:
            if time.monotonic() > deadline or stop.is_set():
                raise
            logger.info("waiting for %s (%s)", what, e)
            stop.wait(0.5)


def run_on_event(event: threading.Event, stop: threading.Event, fn: Callable[[], Any],
                 failed: Callable[[], str], logger: logging.Logger) -> None:
    """Call `fn` each time `event` is set, until `stop`; a failure is logged (the message from
    `failed()`) and the loop goes on, so a bad update leaves the previous state in place."""
    while not stop.is_set():
        if not event.wait(0.2):
            continue
        event.clear()
        try:
            fn()
        except Exception:
            logger.exception(failed())


def iter_arrays(body: Any) -> Iterable[np.ndarray]:
    """Every numpy array inside a decoded body (depth first); handy for checks."""
    if isinstance(body, np.ndarray):
        yield body
    elif isinstance(body, dict):
        for v in body.values():
            yield from iter_arrays(v)
    elif isinstance(body, (list, tuple)):
        for v in body:
            yield from iter_arrays(v)
