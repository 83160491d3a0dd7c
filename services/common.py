"""What every service main shares: the command-line arguments of a node (--connect, --robot,
--prefix, --model, --height, --zenoh-config), the fields every node's configuration shares
(`NodeConfig`) and the one way a main builds its configuration from the parsed arguments
(`config_from_args`), the map-source arguments of the map store and
the simulator, the parameter bootstrap (get the gateway's current set, then follow updates)
and the entry point (logging, exit status: EXIT_CONFIG for a configuration error, which the
supervisor never restarts).

Imports shared.wire only; a service's own logic stays in its service.py.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import logging
import math
import os
import sys
import threading
from collections.abc import Callable
from typing import Any, TypeVar

from shared.maps.source import MapSource
from shared.osutil import EXIT_CONFIG
from shared.safety.dynamics import MODELS
from shared.wire.validate import epoch_of

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"
# A real-time process hands the GIL on after this long (CPython's default is 5 ms: a thread
# running Python would hold the tick's thread up to a whole period at 200 Hz).
REALTIME_SWITCH_INTERVAL_S = 0.0002
BACKGROUND_NICE = -10  # a background thread of a real-time process: below the tick, above everything else


def realtime() -> bool:
    """Whether this thread runs under a real-time policy (the supervisor's rt_priority)."""
    return hasattr(os, "sched_getscheduler") and os.sched_getscheduler(0) in (os.SCHED_FIFO, os.SCHED_RR)


class ConfigError(ValueError):
    """The service's configuration cannot work (run() exits EXIT_CONFIG with the message)."""


def background_thread() -> None:
    """Called first in a loop service's background thread (map loading, observations, replanning):
    drop a real-time policy inherited from the process (the supervisor's rt_priority, docs/design/loop.md),
    so that long work in it never holds a CPU against the tick's threads; at BACKGROUND_NICE, so
    that the ordinary load of the machine rarely preempts it while it holds the GIL the tick needs.
    Linux: pid 0 in sched_setscheduler is the calling thread. A no-op at normal priority."""
    if not realtime():
        return
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), BACKGROUND_NICE)  # this thread's
    except OSError as e:  # allowed to a process that was allowed real-time; say so if it is not
        logging.getLogger(__name__).warning("could not move a background thread off real-time priority: %s", e)


def settle_heap() -> None:
    """Called once a loop service is set up, before it announces: collect, then freeze what
    exists (imports, map, compiled kernels) out of the cyclic GC, so a full collection during
    the loop scans only what the loop allocates (CPython's gen-2 pass over everything costs ms)."""
    gc.collect()
    gc.freeze()


def endpoints(text: str | None) -> list[str]:
    """"tcp/a:1, tcp/b:2" -> ["tcp/a:1", "tcp/b:2"] (empty items dropped; None -> [])."""
    return [e.strip() for e in text.split(",") if e.strip()] if text else []


@dataclasses.dataclass(frozen=True, kw_only=True)
class NodeConfig:
    """The fields of every node's configuration that add_node_args' flags set (--connect, --robot);
    a service's config derives from it and declares the others it has (prefix, zenoh_config_file,
    model, height, ...). Keyword-only, so a derived config keeps its own positional fields."""

    connect: list[str] = dataclasses.field(default_factory=lambda: [DEFAULT_CONNECT])  # Zenoh router endpoints
    robot: str = "r0"


C = TypeVar("C")


def check_positive(config: Any, *names: str) -> None:
    """ValueError unless each field `names` of `config` is a finite number > 0 (a timeout, a
    period: 0 or less would give up at once or never tick; NaN compares false everywhere)."""
    for name in names:
        v = getattr(config, name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
            raise ValueError(f"{name}: expected a finite number > 0, got {v!r}")


def config_from_args(cls: type[C], a: argparse.Namespace, **given: Any) -> C:
    """A service's config dataclass `cls` from the parsed arguments `a` (add_node_args' and its own):
    every field named as an argument takes its value (`connect` through endpoints(), `zenoh_config_file`
    from --zenoh-config), `given` sets the others (arguments under another name, or converted), and a
    field neither names keeps its default. The config's own checks run as usual; a ValueError of theirs
    becomes a ConfigError (run() exits EXIT_CONFIG: restarting cannot mend a bad setting)."""
    args = vars(a)
    values: dict[str, Any] = {}
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        if f.name in given:
            continue
        if f.name == "connect" and "connect" in args:
            values["connect"] = endpoints(args["connect"])
        elif f.name == "zenoh_config_file" and "zenoh_config" in args:
            values["zenoh_config_file"] = args["zenoh_config"]
        elif f.name in args:
            values[f.name] = args[f.name]
    try:
        return cls(**values, **given)
    except ConfigError:
        raise
    except ValueError as e:
        raise ConfigError(f"{cls.__name__}: {e}") from e


def add_node_args(ap: argparse.ArgumentParser, *, robot: str = "r0", prefix: bool = False,
                  zenoh_config: bool = False, model: str | None = None, model_help: str | None = None,
                  height: float | None = None) -> None:
    """--connect and --robot; with prefix=True --prefix, with zenoh_config=True --zenoh-config,
    with a default `model` --model (choices shared.safety.dynamics.MODELS), with a default `height` --height."""
    ap.add_argument("--connect", default=DEFAULT_CONNECT, help="comma-separated Zenoh router endpoints")
    ap.add_argument("--robot", default=robot)
    if prefix:
        ap.add_argument("--prefix", default="splatpilot")
    if zenoh_config:
        ap.add_argument("--zenoh-config", default=None, help="json5 Zenoh config file")
    if model is not None:
        ap.add_argument("--model", default=model, choices=list(MODELS), help=model_help)
    if height is not None:
        ap.add_argument("--height", type=float, default=height, help="unicycle sensing height [m]")


def floats(text: str | None) -> tuple[float, ...] | None:
    """"1, 2,3" -> (1.0, 2.0, 3.0); an argparse type."""
    if text is None:
        return None
    try:
        return tuple(float(v) for v in text.replace(" ", "").split(",") if v)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None


def optional_floats(text: str | None) -> tuple[float, ...] | None:
    """floats(), with an empty value meaning "not given" (None): a graph var left at ""."""
    return None if text is None or not text.strip() else floats(text)


def _optional_str(text: str) -> str | None:
    return text or None


def add_map_source_args(ap: argparse.ArgumentParser, required: bool = True) -> None:
    """--scene | --ply and the transform of the map (shared.maps.source.MapSource). An empty value
    (`--scene=`, `--ply=`, `--translation=`) means not given, so a graph can pass both, one of them
    empty (deploy/graph.toml: vars scene, ply, ply_scale, ply_translation)."""
    src = ap.add_mutually_exclusive_group(required=required)
    src.add_argument("--scene", type=_optional_str, help="procedural scene name (shared.maps.scenes.SCENE_NAMES)")
    src.add_argument("--ply", type=_optional_str, help="3DGS PLY file")
    ap.add_argument("--scene-seed", type=int, default=0)
    ap.add_argument("--scale", type=float, default=1.0)
    ap.add_argument("--rotation", type=optional_floats, default=None,
                    help="w,x,y,z quaternion or 9 numbers (3x3 row-major)")
    ap.add_argument("--translation", type=optional_floats, default=None, help="x,y,z")
    ap.add_argument("--min-opacity", type=float, default=0.0)


def map_source_from_args(a: argparse.Namespace) -> MapSource:
    """The map source of --scene / --ply; ConfigError for an unknown scene or a PLY that is not a
    readable file (checked here, before any loading, so the service fails at once)."""
    import os

    if a.scene:
        from shared.maps.scenes import ALL_SCENE_NAMES

        if a.scene not in ALL_SCENE_NAMES:
            raise ConfigError(f"--scene {a.scene!r}: unknown scene; expected one of {', '.join(ALL_SCENE_NAMES)}")
    if a.ply and not (os.path.isfile(a.ply) and os.access(a.ply, os.R_OK)):
        raise ConfigError(f"--ply {a.ply!r}: no such readable file")
    try:
        return MapSource(scene=a.scene, ply=a.ply, scene_seed=a.scene_seed, scale=a.scale, rotation=a.rotation,
                         translation=a.translation, min_opacity=a.min_opacity)
    except ValueError as e:
        raise ConfigError(f"map source: {e}") from e


def get_params(node: Any, timeout: float = 1.0) -> dict | None:
    """The gateway's current parameter body {version, params, epoch}, or None when no gateway
    answered (the service then starts from shared.params.Params() and follows updates)."""
    got = node.get(node.keys.params, "params.get", {}, timeout=timeout, reply_kind="params")
    if got and got[0].get("ok", True) and "params" in got[0]:
        return got[0]  # type: ignore[no-any-return]
    return None


def follow_params(node: Any, on_params: Callable[[dict], None], initial: dict | None) -> None:
    """Apply `initial` (from get_params) if any, then every published parameter set."""
    if initial is not None:
        on_params(initial)
    node.subscribe(node.keys.params, "params", on_params)


class HoldEstimator:
    """How long the command for a robot's state will be held: the simulator's period, measured from
    that robot's states' t and stamps in the same run (epoch), 0.1 ms to 1 s; else the fallback
    (1 / control_hz). The tick-to-tick shield is checked for this hold (shared.safety.backup_shield
    shield_clear, services.controller.shielding). One estimator per robot: the safety service has
    one, the site safety service one per robot of the fleet."""

    MIN_S, MAX_S = 1e-4, 1.0

    def __init__(self) -> None:
        self._last: tuple[str | None, int, float] | None = None  # (epoch, stamp, t) of the last timed state

    def reset(self) -> None:
        self._last = None

    def hold_s(self, body: dict, fallback_s: float) -> float:
        """The hold for this state (a skipped stamp divides the time; another run starts over)."""
        t, stamp, epoch = body.get("t"), body.get("stamp"), epoch_of(body)
        last, hold = self._last, fallback_s
        if isinstance(t, bool) or isinstance(stamp, bool):  # not a time, not a stamp
            return hold
        if isinstance(t, (int, float)) and isinstance(stamp, int) and math.isfinite(t):
            if last is not None and last[0] == epoch and stamp > last[1]:
                period = (float(t) - last[2]) / (stamp - last[1])
                hold = period if self.MIN_S <= period <= self.MAX_S else hold
            self._last = (epoch, stamp, float(t))
        return hold


class _DropOnOSError:
    """A text stream whose write/flush drop their text on OSError (ENOSPC, EROFS, EIO) instead of raising."""

    def __init__(self, stream: Any) -> None:
        self._stream = stream

    def write(self, text: str) -> int:
        try:
            return int(self._stream.write(text))
        except OSError:
            return len(text)

    def flush(self) -> None:
        try:
            self._stream.flush()
        except OSError:
            pass

    def __getattr__(self, name: str) -> Any:
        return getattr(self._stream, name)


def run(main: Callable[[Any], int], parse_args: Callable[[], Any]) -> None:
    """A service's `python -m` entry: INFO logging to stderr, then sys.exit(main(parse_args())).
    Bad arguments (argparse's usage error) or a ConfigError exit EXIT_CONFIG with the cause on stderr.
    stdout and stderr (the service's log file, under the supervisor) drop what they cannot write: a
    full or read-only log disk never stops a service (issue 33 item 2)."""
    sys.stdout, sys.stderr = _DropOnOSError(sys.stdout), _DropOnOSError(sys.stderr)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if realtime():
        sys.setswitchinterval(REALTIME_SWITCH_INTERVAL_S)
    try:
        config = parse_args()
    except SystemExit as e:
        if e.code in (0, None):
            raise
        sys.exit(EXIT_CONFIG)  # argparse printed the usage and the error
    except ConfigError as e:
        logging.getLogger("splatpilot").error("configuration error: %s", e)
        sys.exit(EXIT_CONFIG)
    try:
        rc = main(config)
    except ConfigError as e:
        logging.getLogger("splatpilot").error("configuration error: %s", e)
        sys.exit(EXIT_CONFIG)
    sys.exit(rc)
