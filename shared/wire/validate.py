"""Body checks per message kind: types, shapes, finiteness and ranges, before any handler.

`ServiceNode.subscribe` and `.queryable` run `validate(kind, body)` after `decode`: a body
that fails raises `WireError`, is counted in `bad_messages[key]` (a query gets an error
reply) and never reaches the handler. Fields a kind does not list here are not checked
(the consumer reads them with .get and its own checks); listed fields are checked when
present, and the `required` ones must be present. Limits (MAX_*) bound the work one
message can cause: `safety.risk_query` takes at most MAX_RISK_POINTS points.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from shared.wire.codec import WireError

MAX_RISK_POINTS = 4096  # points of one safety/risk query; more -> an error reply
MAX_STATE_DIM = 32  # length of a state / input / row vector
MAX_STAMP = 2**62
MAX_TEXT = 256  # ids, ops, statuses, reasons

Check = Callable[[str, Any], None]


def _integer(lo: int = 0, hi: int = MAX_STAMP) -> Check:
    def check(name: str, v: Any) -> None:
        if isinstance(v, bool) or not isinstance(v, int):
            raise WireError(f"{name}: expected an integer, got {type(v).__name__}")
        if not lo <= v <= hi:
            raise WireError(f"{name}: {v} outside [{lo}, {hi}]")
    return check


def _number(lo: float = -math.inf, hi: float = math.inf) -> Check:
    def check(name: str, v: Any) -> None:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise WireError(f"{name}: expected a number, got {type(v).__name__}")
        if not math.isfinite(v) or not lo <= v <= hi:
            raise WireError(f"{name}: {v!r} is not a finite number in [{lo}, {hi}]")
    return check


def _text(choices: tuple[str, ...] | None = None) -> Check:
    def check(name: str, v: Any) -> None:
        if not isinstance(v, str) or len(v) > MAX_TEXT:
            raise WireError(f"{name}: expected a string of at most {MAX_TEXT} characters")
        if choices is not None and v not in choices:
            raise WireError(f"{name}: {v!r} is not one of {list(choices)}")
    return check


def _array(shape: tuple[int | None, ...], max_rows: int = MAX_STATE_DIM) -> Check:
    """Finite real numbers (a list or a numeric array) of `shape` (None: any length up to max_rows)."""
    def check(name: str, v: Any) -> None:
        if isinstance(v, np.ndarray):
            if v.dtype.kind not in "iuf":
                raise WireError(f"{name}: expected real numbers, got dtype {v.dtype.str}")
            a = v
        elif isinstance(v, (list, tuple)):
            if len(v) > max_rows:
                raise WireError(f"{name}: {len(v)} rows, at most {max_rows}")
            try:
                a = np.asarray(v, dtype=np.float64)
            except (TypeError, ValueError) as e:
                raise WireError(f"{name}: expected numbers: {e}") from e
        else:
            raise WireError(f"{name}: expected an array, got {type(v).__name__}")
        if a.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, a.shape, strict=True)):
            raise WireError(f"{name}: expected shape {list(shape)}, got {list(a.shape)}")
        if a.ndim and a.shape[0] > max_rows:
            raise WireError(f"{name}: {a.shape[0]} rows, at most {max_rows}")
        if a.dtype.kind == "f" and not np.isfinite(a).all():
            raise WireError(f"{name}: expected finite numbers")
    return check


def _not_nan(name: str, v: Any) -> None:
    """A number, possibly infinite (e.g. rho_min with no splat in range), never NaN."""
    if isinstance(v, bool) or not isinstance(v, (int, float)) or math.isnan(v):
        raise WireError(f"{name}: expected a number (not NaN), got {v!r}")


def _mapping(name: str, v: Any) -> None:
    if not isinstance(v, dict):
        raise WireError(f"{name}: expected a map, got {type(v).__name__}")


def _counts(name: str, v: Any) -> None:
    """{text: integer >= 0 or number}, at most 64 entries (heartbeat counters and gauges)."""
    if not isinstance(v, dict) or len(v) > 64:
        raise WireError(f"{name}: expected a map of at most 64 entries")
    for k, n in v.items():
        _text()(f"{name} key", k)
        _number()(f"{name}[{k}]", n)


def _optional_number(name: str, v: Any) -> None:
    if v is not None:
        _number()(name, v)


MAX_LINKS = 64  # peers / routers listed in one heartbeat's `links`


def _links(name: str, v: Any) -> None:
    """{"zid": text | None, "peers": [text], "routers": [text]} (a heartbeat's direct Zenoh links)."""
    if not isinstance(v, dict):
        raise WireError(f"{name}: expected a map, got {type(v).__name__}")
    if v.get("zid") is not None:
        _text()(f"{name}.zid", v["zid"])
    for part in ("peers", "routers"):
        ids = v.get(part, [])
        if not isinstance(ids, list) or len(ids) > MAX_LINKS:
            raise WireError(f"{name}.{part}: expected a list of at most {MAX_LINKS} ids")
        for z in ids:
            _text()(f"{name}.{part}[]", z)


STAMP = _integer()
VEC = _array((None,))
VEC3 = _array((3,))

# kind -> (required fields, {field: check}); fields not in the map are not checked here
SCHEMAS: dict[str, tuple[tuple[str, ...], dict[str, Check]]] = {
    "sim.state": (("stamp", "seq", "x"), {"stamp": STAMP, "seq": STAMP, "x": VEC, "t": _number(),
                                          "t_wall": _number(), "epoch": _text()}),
    "sim.collision": (("stamp", "position"), {"stamp": STAMP, "position": VEC3}),
    "sim.control": (("op",), {"op": _text(("latency", "reset", "pause", "resume", "status"))}),
    "sim.status": (("op",), {"op": _text(("latency", "status"))}),
    "sim.observation": (("stamp", "pose"), {"stamp": STAMP, "pose": _mapping}),
    "safety.terms": (("stamp", "map_version", "h", "row_A", "row_b", "psi1", "rho_min", "compute_ms"),
                     {"stamp": STAMP, "epoch": _text(), "map_version": STAMP, "params_version": STAMP, "h": _number(),
                      "row_A": VEC, "row_b": _number(), "psi1": _number(), "rho_min": _not_nan,
                      "compute_ms": _number(0.0)}),
    "safety.risk_query": (("points",), {"points": _array((None, 3), MAX_RISK_POINTS)}),
    "ctrl.cmd": (("stamp", "u"), {"stamp": STAMP, "u": VEC, "status": _text(), "look_yaw": _optional_number}),
    "ctrl.telemetry": (("stamp",), {"stamp": STAMP, "params_version": STAMP}),
    "ctrl.goal": (("op", "id"), {"op": _text(("set", "cancel")), "id": _text(), "position": VEC3,
                                 "tolerance": _optional_number, "heading": _optional_number}),
    "ctrl.goal_status": (("id", "status"), {"id": _text(), "status": _text()}),
    "params": (("version", "params"), {"version": STAMP, "params": _mapping, "epoch": _text()}),
    "map.version": (("version",), {"version": STAMP}),
    "map.query": (("op",), {"op": _text()}),
    "map.update": (("op",), {"op": _text()}),
    "eig.directions": (("stamp", "map_version"),  # the controller needs d_pi, d_eta, grad_norm too (it checks)
                       {"stamp": STAMP, "map_version": STAMP, "d_pi": VEC3, "d_eta": VEC3,
                        "grad_norm": _number(0.0)}),
    "eig.predict": (("map_version", "position", "yaw"), {"map_version": STAMP, "position": VEC3,
                                                         "yaw": _number(-4 * math.pi, 4 * math.pi)}),
    "health": (("service", "seq", "sent", "received"),
               {"service": _text(), "seq": STAMP, "pid": STAMP, "t_wall": _number(), "sent": _counts,
                "received": _counts, "handled": _counts, "gauges": _counts, "links": _links}),
}


def epoch_of(body: dict[str, Any]) -> str | None:
    """The simulator run a state (or the terms answering it) comes from: its stamps start at 0 in
    every run, so (epoch, stamp) names one state. None where the sender names no run."""
    epoch = body.get("epoch")
    return epoch if isinstance(epoch, str) else None


def validate(kind: str | None, body: dict[str, Any]) -> None:
    """Raise WireError if `body` is not a valid body of `kind` (unknown kinds pass)."""
    schema = SCHEMAS.get(kind) if kind is not None else None
    if schema is None:
        return
    required, checks = schema
    missing = [f for f in required if f not in body]
    if missing:
        raise WireError(f"{kind}: missing field(s) {missing}")
    for name, check in checks.items():
        if name in body and (body[name] is not None or name in required):
            check(f"{kind}.{name}", body[name])
