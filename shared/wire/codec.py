"""Message envelope and array encoding: the schema version, the known message kinds and
their required fields, `encode` / `decode`.

The wire: message envelope, key expressions, Zenoh config, and a small service node.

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
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable
from typing import Any

import msgpack
import numpy as np

log = logging.getLogger("splatpilot.wire")

SCHEMA_VERSION = 1

# Generic reply kinds of queryables: a success reply is {"ok": True, ...}; a failure
# reply (the handler raised, or the request was malformed) is {"ok": False, "error": str}.
REPLY_KIND = "reply"
ERROR_KIND = "error"

# Known message kinds -> fields a body must carry (decode checks their presence; extra
# fields are allowed, so a producer may add fields without breaking consumers).
# Unknown kinds are accepted with no field check. docs/reference/wire.md documents every field.
KINDS: dict[str, tuple[str, ...]] = {
    # simulator
    "sim.state": ("stamp", "seq", "x"),
    "sim.collision": ("stamp", "position"),
    "sim.control": ("op",),  # query: reset | pause | resume | status | latency
    "sim.status": ("op",),  # query, read-only: status | latency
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
    "eig.predict": ("map_version", "position", "yaw"),  # query -> {map_version, ids [K], fisher [K, 3]}
    # planner
    "plan.request": ("goal_id", "goal"),  # query: start [3] optional (else the latest sim state)
    "plan.path": ("goal_id", "plan_version", "ok"),
    # recorder
    "recorder.status": (),  # query with an empty body -> {path, received, logged, map_version}
    # every service (ServiceNode's heartbeat on health/<name>)
    "health": ("service", "seq", "sent", "received"),
    # replies
    REPLY_KIND: ("ok",),
    ERROR_KIND: ("ok", "error"),
}

GOAL_STATUSES = ("planning", "active", "reached", "aborted", "canceled", "unreachable")  # shared.planning.goals



class WireError(ValueError):
    """A payload that is not a valid splatpilot message (or a body that cannot be sent)."""



_ND = "__nd__"
_ALLOWED_DTYPE_KINDS = frozenset("biufc")  # bool, int, uint, float, complex


def _check_dtype(dtype: np.dtype, where: str) -> None:
    if dtype.kind not in _ALLOWED_DTYPE_KINDS or dtype.fields is not None or dtype.subdtype is not None:
        raise WireError(f"{where}: dtype {dtype.str!r} is not allowed (numeric dtypes only)")


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        _check_dtype(obj.dtype, "encode")
        arr = obj if obj.flags.c_contiguous else np.array(obj, order="C")  # (ascontiguousarray makes 0-d 1-d)
        return {
            _ND: True,
            "dtype": arr.dtype.str,
            "shape": list(arr.shape),
            "data": memoryview(arr.reshape(-1).view(np.uint8))  # type: ignore[arg-type]  # ndarray has the buffer protocol,
        }
    if isinstance(obj, (np.bool_, np.integer, np.floating)):
        return obj.item()
    if isinstance(obj, np.generic):  # complex, datetime, object, ... scalars (complex arrays are fine)
        raise WireError(f"encode: numpy scalar of dtype {obj.dtype.str!r} cannot be sent; wrap it in an array")
    if isinstance(obj, (set, frozenset)):
        return list(obj)
    raise WireError(f"encode: cannot encode an object of type {type(obj).__name__}")


def encode(kind: str, body: dict[str, Any]) -> bytes:
    """Pack `body` as a message of `kind` (numpy arrays and scalars allowed anywhere)."""
    if not isinstance(kind, str) or not kind:
        raise WireError(f"encode: kind must be a non-empty string, got {kind!r}")
    if not isinstance(body, dict):
        raise WireError(f"encode: body must be a dict, got {type(body).__name__}")
    try:
        packed: bytes = msgpack.packb({"v": SCHEMA_VERSION, "kind": kind, "body": body}, default=_default,
                                      use_bin_type=True)
        return packed
    except WireError:
        raise
    except (TypeError, ValueError, OverflowError) as e:
        raise WireError(f"encode: cannot encode body of kind {kind!r}: {e}") from e


def _object_hook(obj: dict[str, Any]) -> Any:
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


def decode(payload: bytes | bytearray | memoryview, expect_kind: str | None = None) -> dict[str, Any]:
    """Unpack a message; return its body. Raise WireError naming what is wrong.

    With `expect_kind`, a message of another kind is an error. A known kind (see KINDS)
    must carry its required fields.
    """
    kind, body = decode_message(payload)
    if expect_kind is not None and kind != expect_kind:
        raise WireError(f"wrong kind: expected {expect_kind!r}, got {kind!r}")
    return body


def decode_message(payload: bytes | bytearray | memoryview) -> tuple[str, dict[str, Any]]:
    """Unpack a message of any kind; return (kind, body). Raise WireError if malformed."""
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise WireError(f"payload must be bytes, got {type(payload).__name__}")
    try:
        msg = msgpack.unpackb(payload, raw=False, object_hook=_object_hook, strict_map_key=True)
    except WireError:
        raise
    except Exception as e:  # msgpack raises several types (ExtraData, FormatError, ValueError, ...)
        raise WireError(
            f"malformed payload ({len(payload)} bytes): not a msgpack message: {type(e).__name__}: {e}"
        ) from e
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
