"""The recorder: one rerun recording (.rrd) per run, written from the wire.

    python -m services.recorder --connect tcp/127.0.0.1:7447 --robot r0 --out runs/logs/run.rrd

Subscribes `sim.state`, `ctrl.telemetry`, `ctrl.goal_status`, `map.version`,
`eig.directions`, `sim.collision` and `plan.path`, and writes what they carry into a rerun file sink
(`RecordingStream.save`, with a default blueprint so the file opens ready to read):

    world/splats            Points3D   the map (fetched with shared.wire.mapwire.fetch_map at start
                                       and again on every new map.version; at most
                                       `max_splats`, a fixed random subset), coloured by
                                       the splats' RGB (SH DC) or, when the map carries
                                       pos_var, by their position uncertainty sqrt(pos_var)
    world/robot             Points3D   the robot position, every state
    world/trajectory/<k>    LineStrips3D  the path, a point every `traj_step_m` of motion, in
                                       segments of `traj_segment` points (each segment is
                                       re-logged as it grows, so the file grows with the path
                                       length, not with its square)
    world/goal              Points3D   the goal (red active, green reached, grey otherwise)
    world/eig/d_pi, d_eta   Arrows3D   the perception directions from the robot position
    world/collisions        Points3D   contacts reported by the simulator
    world/plan              LineStrips3D  the planner's newest route (events/plan: versions, no-route reasons)
    barrier/h_s, h_pi, h_eta           Scalars (from ctrl.telemetry)
    qp/delta_pi, delta_eta, lambda_s, lambda_pi, lambda_eta, qp_ms   Scalars
    timing/latency_ms, ctrl_ms, safety_ms, state_hop_ms, handoff_ms  Scalars
    ctrl/status             TextLog    the QP / watchdog status, when it changes
    events/goal, events/map TextLog    goal status changes, map versions

Timelines: "tick" (sequence = the state stamp) and "time" (duration = simulated time t
of that state [s]); rows sent with rr.log also get rerun's "log_time". Messages without a stamp (goal
status, map versions) take the latest state's tick and time.

Zenoh callbacks only enqueue; one writer thread (the main one) logs, so the rerun
thread-local time is never shared between threads. The per-tick series (robot position,
scalars) are buffered and sent with `send_columns` every 0.5 s, which costs a list append
per value instead of an `rr.log` call; rows then carry "tick" and "time" but no "log_time". The map is
fetched on its own
thread. Queryable `recorder/status` (kind recorder.status, empty body) ->
{path, received {topic: n}, logged {topic: n}, queued, dropped {topic: n}, map_version, n_splats_logged, errors,
web_url, grpc_url, web_error}.

Live view (`serve_web_port`, `--serve-web PORT`; off by default): the same RecordingStream
gets two sinks (`set_sinks(FileSink(path), GrpcServerSink("127.0.0.1", grpc port))`), so the
.rrd is written as before and a gRPC server buffers the recording (up to
`web_memory_limit`, oldest data dropped first, static data kept) for viewers that connect
late. The web viewer (HTML + wasm, bundled in the rerun wheel: no network needed) is served
by a child process, the wheel's `rerun --serve-web --bind 127.0.0.1 ... <grpc url>` (the
in-process `rr.serve_web_viewer` binds every interface), so both ports listen on loopback
only. Its URL, http://127.0.0.1:<port>/?url=<grpc url>, is in the status reply (`web_url`;
the gateway relays it on GET /recorder and the dashboard links it). The child dies with
the recorder (PR_SET_PDEATHSIG on Linux, and it is stopped on exit).
On SIGINT/SIGTERM (or `stop`) the Zenoh session is closed first, the queue drained, then
the recording is flushed and its file closed (footer written), so the .rrd is complete.

Segments (`segment_s` > 0, `--segment-s`; the graph uses 10 s; not with the live view): every
segment_s the buffered series are sent, the open file is renamed <stem>.part<k><suffix>
(k = 1, 2, ...) and the stream saved to a fresh file at `path`, which closes the renamed one
with its footer. So a kill -9 loses at most the open segment (the one at `path`), and every
closed part passes `rerun rrd verify`. The parts are one recording (same recording id):
`rerun run.part*.rrd run.rrd` opens them together; the map and static styles are in the first.
Every part carries the default blueprint, from one blueprint stream per recorder (BlueprintSource:
`rec.save(..., default_blueprint=...)` per segment leaked a rerun stream each time, ~6 MB/min).
"""

from __future__ import annotations

import logging
import math
import os
import queue
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from services.recorder.web_viewer import LOOPBACK, free_port, start_web_viewer, stop_web_viewer
from shared.maps.splatmap import SH_C0
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode

log = logging.getLogger("splatpilot.recorder")

SERVICE_NAME = "recorder"
COLOR_MODES = ("auto", "rgb", "uncertainty")

BARRIER_FIELDS = ("h_s", "h_pi", "h_eta")
QP_FIELDS = ("delta_pi", "delta_eta", "lambda_s", "lambda_pi", "lambda_eta", "qp_ms")
TIMING_FIELDS = ("latency_ms", "ctrl_ms", "safety_ms", "state_hop_ms", "handoff_ms")
TOPICS = ("sim.state", "ctrl.telemetry", "ctrl.goal_status", "map.version", "eig.directions", "sim.collision",
          "plan.path", "map")

_GOAL_COLORS = {"active": (230, 50, 50), "reached": (40, 200, 80)}
_ROBOT_COLOR = (60, 120, 255)


@dataclass(frozen=True)
class RecorderConfig:
    out: str  # path of the .rrd file (its folder is created)
    connect: list[str] = field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    robot: str = "r0"
    prefix: str = "splatpilot"
    max_splats: int = 100_000  # splats logged per map version (a fixed random subset beyond that)
    color_by: str = "auto"  # auto (uncertainty when the map has pos_var, else rgb) | rgb | uncertainty
    traj_step_m: float = 0.02  # a trajectory point every this much motion [m]
    traj_segment: int = 200  # points per trajectory segment entity
    map_timeout_s: float = 30.0  # one fetch attempt; retried while the map store is missing
    application_id: str = "splatpilot"
    zenoh_config_file: str | None = None
    serve_web_port: int | None = None  # None: no live view; else the web viewer's port (0: a free one)
    grpc_port: int = 0  # the live view's gRPC server port (0: a free one); only with serve_web_port
    web_memory_limit: str = "1GiB"  # what the gRPC server buffers for late viewers
    segment_s: float = 0.0  # > 0: close the file every this many seconds, as <stem>.part<k><suffix>
    max_queued: int = 3000  # messages waiting for the writer (~15 s of the loop's); beyond: dropped, counted

    def __post_init__(self) -> None:
        if not self.out:
            raise ValueError("out: expected a file path")
        if self.color_by not in COLOR_MODES:
            raise ValueError(f"color_by: expected one of {COLOR_MODES}, got {self.color_by!r}")
        if self.max_splats < 1:
            raise ValueError(f"max_splats: expected >= 1, got {self.max_splats}")
        if not (math.isfinite(self.traj_step_m) and self.traj_step_m >= 0):
            raise ValueError(f"traj_step_m: expected a finite number >= 0, got {self.traj_step_m}")
        if not (math.isfinite(self.segment_s) and self.segment_s >= 0):
            raise ValueError(f"segment_s: expected a finite number >= 0, got {self.segment_s}")
        if self.max_queued < 1:
            raise ValueError(f"max_queued: expected >= 1, got {self.max_queued}")
        if self.traj_segment < 2:
            raise ValueError(f"traj_segment: expected >= 2, got {self.traj_segment}")
        for name in ("serve_web_port", "grpc_port"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, int) and 0 <= v <= 65535):
                raise ValueError(f"{name}: expected a port in [0, 65535], got {v!r}")


# ---------------------------------------------------------------------------- pure helpers


def subsample_index(n: int, max_n: int, seed: int = 0) -> np.ndarray:
    """Rows of a map of n splats to log: all of them, or a fixed random subset of max_n
    (sorted; the same subset for the same n, so re-logged versions line up)."""
    if n <= max_n:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, size=max_n, replace=False))


def _ramp(t: np.ndarray) -> np.ndarray:
    """t in [0, 1] -> uint8 RGB on a dark-blue -> teal -> yellow ramp (viridis-like)."""
    stops = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], dtype=np.float64)
    x = np.clip(t, 0.0, 1.0) * (len(stops) - 1)
    i = np.minimum(x.astype(np.int64), len(stops) - 2)
    f = (x - i)[:, None]
    return (stops[i] * (1 - f) + stops[i + 1] * f).astype(np.uint8)


def splat_colors(sh_dc: np.ndarray,  # [N, 3] SH DC coefficients
                 pos_var: np.ndarray | None,  # [N] position variance [m^2], or None
                 mode: str = "auto") -> tuple[np.ndarray, str]:
    """uint8 colours [N, 3] and the mode used ("rgb" or "uncertainty").

    rgb: 0.5 + C0 * sh_dc clipped to [0, 1]. uncertainty: sigma = sqrt(pos_var) scaled by
    its 99th percentile onto a blue -> yellow ramp (yellow = most uncertain)."""
    if mode not in COLOR_MODES:
        raise ValueError(f"mode: expected one of {COLOR_MODES}, got {mode!r}")
    if mode == "uncertainty" and pos_var is None:
        raise ValueError("mode 'uncertainty' needs pos_var; the map has none")
    if pos_var is not None and mode in ("auto", "uncertainty"):
        sigma = np.sqrt(np.maximum(np.asarray(pos_var, dtype=np.float64), 0.0))
        top = float(np.percentile(sigma, 99)) if len(sigma) else 0.0
        return _ramp(sigma / top if top > 0 else np.zeros_like(sigma)), "uncertainty"
    rgb = np.clip(0.5 + SH_C0 * np.asarray(sh_dc, dtype=np.float64), 0.0, 1.0)
    return (rgb * 255).astype(np.uint8), "rgb"


def default_blueprint():
    """A 3D view of world/ beside time series of barrier/, qp/ and timing/, and the text logs."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(origin="world", name="world"),
                rrb.TextLogView(origin="/", contents=["+ /ctrl/**", "+ /events/**"], name="events"),
                row_shares=[4, 1],
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="barrier", name="barriers h"),
                rrb.TimeSeriesView(origin="qp", name="QP slacks, duals, solve time"),
                rrb.TimeSeriesView(origin="timing", name="timing [ms]"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


def _finite(v: Any) -> float | None:
    if v is None or isinstance(v, bool):
        return None
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _vec3(v: Any) -> np.ndarray | None:
    try:
        a = np.asarray(v, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        return None
    return a[:3] if a.size >= 3 and np.isfinite(a[:3]).all() else None


# ---------------------------------------------------------------------------- the writer


class _Columns:
    """Per-entity buffers of (tick, time, value) sent as one `send_columns` call each:
    the per-tick series (robot position, scalars) cost a list append per value instead of
    an `rr.log` call (state + telemetry: 0.92 -> 0.17 ms per tick, measured on a loaded
    2-core machine)."""

    def __init__(self) -> None:
        self.rows: dict[str, tuple[list[int], list[float], list]] = {}

    def add(self, entity: str, tick: int, time_s: float, value) -> None:
        ticks, times, values = self.rows.setdefault(entity, ([], [], []))
        ticks.append(tick)
        times.append(time_s)
        values.append(value)

    def send(self, rr, rec) -> int:
        n = 0
        for entity, (ticks, times, values) in self.rows.items():
            if not ticks:
                continue
            try:
                indexes = [rr.TimeColumn("tick", sequence=np.asarray(ticks, dtype=np.int64)),
                           rr.TimeColumn("time", duration=np.asarray(times, dtype=np.float64))]
                if entity == "world/robot":
                    columns = rr.Points3D.columns(positions=np.asarray(values, dtype=np.float32)).partition(
                        np.ones(len(values), dtype=np.int32))
                else:
                    columns = rr.Scalars.columns(scalars=np.asarray(values, dtype=np.float64))
                rec.send_columns(entity, indexes=indexes, columns=columns)
                n += len(ticks)
            finally:  # a batch that cannot be sent is dropped, not retried forever
                ticks.clear()
                times.clear()
                values.clear()
        return n


class Inbox:
    """The Zenoh callbacks' hand-off to the writer thread, bounded: a writer that falls behind (a
    busy machine; the recorder runs niced) drops the newest messages and counts them per topic
    instead of holding an ever longer backlog in memory. `put` (the map fetcher's) waits for room."""

    def __init__(self, maxsize: int) -> None:
        self.queue: queue.Queue[tuple[str, Any]] = queue.Queue(maxsize=maxsize)
        self.dropped: dict[str, int] = {}
        self._lock = threading.Lock()

    def offer(self, topic: str, body: Any) -> bool:
        try:
            self.queue.put_nowait((topic, body))
            return True
        except queue.Full:
            with self._lock:
                self.dropped[topic] = self.dropped.get(topic, 0) + 1
            return False

    def put(self, item: tuple[str, Any], timeout: float | None = None) -> None:
        self.queue.put(item, timeout=timeout)

    def get(self, timeout: float | None = None) -> tuple[str, Any]:
        return self.queue.get(timeout=timeout)

    def get_nowait(self) -> tuple[str, Any]:
        return self.queue.get_nowait()

    def qsize(self) -> int:
        return self.queue.qsize()


class Recorder:
    """Turns message bodies into rerun log calls on one RecordingStream (no transport).

    Call `handle(topic, body)` from a single thread; `topic` is a message kind of TOPICS
    ("map" carries (version, SplatMap) from the map fetcher). The per-tick series are
    buffered and sent every `flush_s` seconds (`maybe_flush`) and by `close()`."""

    def __init__(self, rec, config: RecorderConfig, flush_s: float = 0.5) -> None:
        import rerun as rr

        self.rr = rr
        self.rec = rec
        self.config = config
        self.flush_s = flush_s
        self._cols = _Columns()
        self._last_flush = time.monotonic()
        self.restyle()
        self.tick = 0
        self.time_s = 0.0
        self.position: np.ndarray | None = None
        self._pending_directions: list[dict] = []  # eig.directions seen before any state
        self.map_version: int | None = None
        self.n_splats_logged = 0
        self.logged: dict[str, int] = {t: 0 for t in TOPICS}
        self.errors = 0
        self._status: str | None = None
        self._segment: list[np.ndarray] = []
        self._segment_k = 0
        self._last_traj: np.ndarray | None = None

    def restyle(self) -> None:
        """The robot style, static (once per file), so each temporal row carries positions only."""
        self.rec.log("world/robot", self.rr.Points3D.from_fields(colors=[_ROBOT_COLOR], radii=[0.12]), static=True)

    def _time(self, stamp: Any = None, t: Any = None) -> None:
        if isinstance(stamp, (int, np.integer)) and not isinstance(stamp, bool):
            self.tick = int(stamp)
        ft = _finite(t)
        if ft is not None:
            self.time_s = ft

    def _log(self, entity: str, archetype) -> None:
        """rr.log at the current tick and time (the buffered series carry their own)."""
        self.rec.set_time("tick", sequence=self.tick)
        self.rec.set_time("time", duration=self.time_s)
        self.rec.log(entity, archetype)

    def handle(self, topic: str, body: Any) -> None:
        try:
            getattr(self, "_on_" + topic.replace(".", "_"))(body)
            self.logged[topic] += 1
        except Exception:
            self._error(f"could not log a {topic} message")
        self.maybe_flush()

    def _error(self, what: str) -> None:
        self.errors += 1
        if self.errors <= 5 or self.errors % 1000 == 0:
            log.exception("recorder: %s (%d errors so far)", what, self.errors)

    def maybe_flush(self, force: bool = False) -> None:
        now = time.monotonic()
        if force or now - self._last_flush >= self.flush_s:
            self._last_flush = now
            try:
                self._cols.send(self.rr, self.rec)
            except Exception:
                self._error("could not send the buffered series")

    def close(self, timeout_s: float = 10.0) -> None:
        """Send what is buffered, flush the stream and close its file."""
        self.maybe_flush(force=True)
        self.rec.flush(timeout_sec=timeout_s)
        self.rec.disconnect()

    # -- per topic
    def _on_sim_state(self, body: dict) -> None:
        self._time(body.get("stamp"), body.get("t"))
        p = _vec3(body.get("position"))
        if p is None:
            p = _vec3(body.get("x"))
        if p is None:
            return
        self.position = p
        self._cols.add("world/robot", self.tick, self.time_s, p)
        pending, self._pending_directions = self._pending_directions, []
        for body in pending:
            self._log_directions(body)
        last = self._last_traj
        if last is None or float(np.linalg.norm(p - last)) >= self.config.traj_step_m:
            self._add_traj_point(p)

    def _add_traj_point(self, p: np.ndarray) -> None:
        if len(self._segment) >= self.config.traj_segment:
            self._segment = [self._segment[-1]]  # the next segment starts where this one ended
            self._segment_k += 1
        self._segment.append(p.astype(np.float32))
        self._last_traj = p
        if len(self._segment) >= 2:
            self._log(f"world/trajectory/{self._segment_k:05d}",
                         self.rr.LineStrips3D([np.asarray(self._segment)], colors=[_ROBOT_COLOR], radii=0.02))

    def _on_ctrl_telemetry(self, body: dict) -> None:
        rr = self.rr
        self._time(body.get("stamp"), body.get("t_state"))
        for group, names in (("barrier", BARRIER_FIELDS), ("qp", QP_FIELDS), ("timing", TIMING_FIELDS)):
            for name in names:
                v = _finite(body.get(name))
                if v is not None:
                    self._cols.add(f"{group}/{name}", self.tick, self.time_s, v)
        status = body.get("status")
        if status is not None and status != self._status:
            self._status = str(status)
            level = rr.TextLogLevel.INFO if self._status == "ok" else rr.TextLogLevel.WARN
            self._log("ctrl/status", rr.TextLog(f"status {self._status}", level=level))

    def _on_ctrl_goal_status(self, body: dict) -> None:
        rr = self.rr
        self._time()
        status = str(body.get("status"))
        p = _vec3(body.get("position"))
        if p is not None:
            self._log("world/goal", rr.Points3D([p], colors=[_GOAL_COLORS.get(status, (150, 150, 150))],
                                                   radii=0.15, labels=[f"goal {body.get('id')}"]))
        reason = body.get("reason") or ""
        self._log(
            "events/goal",
            rr.TextLog(
                f"goal {body.get('id')} {status}" + (f": {reason}" if reason else ""),
                level=rr.TextLogLevel.WARN if status == "aborted" else rr.TextLogLevel.INFO,
            ),
        )

    def _on_plan_path(self, body: dict) -> None:
        rr = self.rr
        self._time()
        pts = np.asarray(body.get("points", np.empty((0, 3))), dtype=np.float64)
        version = body.get("plan_version")
        if body.get("ok") and pts.ndim == 2 and len(pts) >= 2 and pts.shape[1] == 3 and np.isfinite(pts).all():
            self._log("world/plan", rr.LineStrips3D([pts[::2]], colors=[(250, 190, 40)], radii=0.015,
                                                     labels=[f"plan v{version}"]))
            length = float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())
            self._log("events/plan", rr.TextLog(f"plan v{version} for goal {body.get('goal_id')}: "
                                                f"{len(pts)} samples, {length:.1f} m"))
        else:
            self._log("events/plan", rr.TextLog(f"no route for goal {body.get('goal_id')}: {body.get('reason')} "
                                                f"{body.get('detail', '')}", level=rr.TextLogLevel.WARN))

    def _on_map_version(self, body: dict) -> None:
        pass  # the fetcher thread reacts to versions; this only counts them

    def _on_map(self, item: tuple[int, Any]) -> None:
        rr = self.rr
        version, m = item
        self._time()
        n = len(m)
        idx = subsample_index(n, self.config.max_splats)
        pos_var = None if m.pos_var is None else np.asarray(m.pos_var)[idx]
        colors, mode = splat_colors(np.asarray(m.sh_dc)[idx], pos_var, self.config.color_by)
        radii = np.clip(np.exp(np.asarray(m.log_scales, dtype=np.float32)[idx]).mean(axis=1), 0.004, 0.05)
        self._log("world/splats", rr.Points3D(np.asarray(m.means, dtype=np.float32)[idx], colors=colors,
                                                 radii=radii.astype(np.float32)))
        self.map_version = int(version)
        self.n_splats_logged = len(idx)
        self._log("events/map", rr.TextLog(f"map version {version}: {n} splats ({len(idx)} shown), "
                                              f"coloured by {mode}"))

    def _on_eig_directions(self, body: dict) -> None:
        self._time(body.get("stamp"))
        if self.position is None:
            # messages on different keys may arrive out of order: draw these from the
            # robot position as soon as the first state gives one
            if len(self._pending_directions) < 100:
                self._pending_directions.append(body)
            return
        self._log_directions(body)

    def _log_directions(self, body: dict) -> None:
        rr = self.rr
        for name, color in (("d_pi", (255, 160, 0)), ("d_eta", (200, 0, 200))):
            d = _vec3(body.get(name))
            if d is not None:
                self._log(f"world/eig/{name}", rr.Arrows3D(origins=[self.position], vectors=[d], colors=[color]))

    def _on_sim_collision(self, body: dict) -> None:
        rr = self.rr
        self._time(body.get("stamp"), body.get("t"))
        p = _vec3(body.get("position"))
        if p is not None:
            self._log("world/collisions", rr.Points3D([p], colors=[(255, 0, 0)], radii=0.2))
        self._log("events/collision", rr.TextLog(f"contact at {None if p is None else np.round(p, 3).tolist()} "
                                                    f"clearance {body.get('clearance')}", level=rr.TextLogLevel.ERROR))


# ---------------------------------------------------------------------------- the service


class BlueprintSource:
    """The default blueprint as a fresh in-memory storage for every file sink, from ONE blueprint
    stream per recorder.

    `rec.save(path, default_blueprint=...)` makes a new blueprint RecordingStream on every call,
    and rerun 0.41 never frees it: two threads and ~0.9 MB stay behind per call. With a segment
    every 10 s that was the recorder's steady ~6 MB/min growth in the chaos soak. Here the one
    stream gets a new memory sink, the blueprint is logged into it, and its storage is handed to
    the file sink (`rerun_bindings.save`, what `rec.save` calls). Without those (private) entry
    points only the first file gets the blueprint (`storage()` is then None after the first)."""

    def __init__(self, application_id: str) -> None:
        import rerun as rr

        self.application_id = application_id
        self.blueprint = default_blueprint()
        self._stream = None
        self._bindings = None
        self._fallback_used = False
        try:
            from rerun import bindings
            from rerun.recording_stream import RecordingStream

            self._stream = RecordingStream._from_native(bindings.new_blueprint(
                application_id=application_id, make_default=False, make_thread_default=False, default_enabled=True))
            self._bindings = bindings
        except Exception:  # another rerun version: fall back on the public API
            log.warning("recorder: rerun %s: no reusable blueprint stream; later segments carry no blueprint",
                        getattr(rr, "__version__", "?"))

    def save(self, rec, path: Path) -> None:
        """Point `rec`'s file sink at `path` (a new file), with the blueprint when possible."""
        if self._stream is None or self._bindings is None:
            if self._fallback_used:
                rec.save(str(path))
            else:
                rec.save(str(path), default_blueprint=self.blueprint)
                self._fallback_used = True
            return
        mem = self._stream.memory_recording()  # a new sink: it gets what is logged from now on
        self._stream.set_time("blueprint", sequence=0)
        self.blueprint._log_to_stream(self._stream)
        self._stream.flush()
        self._bindings.save(path=str(path), default_blueprint=mem.storage, recording=rec.to_native(),
                            write_footer=True)


def open_recording(path: Path, application_id: str = "splatpilot", grpc_port: int | None = None,
                   memory_limit: str = "1GiB", blueprints: BlueprintSource | None = None):
    """A RecordingStream saving to `path` with the default blueprint (an existing file at
    `path` is renamed to <stem>.<k><suffix> first, k = 1, 2, ...; `blueprints`: the
    blueprint source to use, see BlueprintSource).

    With `grpc_port` (0: a free one) it also serves the stream over gRPC on 127.0.0.1:
    returns (rec, grpc url or None)."""
    import rerun as rr

    path.parent.mkdir(parents=True, exist_ok=True)
    if path.exists():  # a restarted recorder keeps what its predecessor wrote
        k = 1
        while (kept := path.with_name(f"{path.stem}.{k}{path.suffix}")).exists():
            k += 1
        path.rename(kept)
        log.warning("recorder: %s existed; kept it as %s", path, kept.name)
    rec = rr.RecordingStream(application_id)
    if grpc_port is None:
        if blueprints is None:
            rec.save(str(path), default_blueprint=default_blueprint())
        else:
            blueprints.save(rec, path)
        return rec, None
    sink = rr.GrpcServerSink(bind_ip=LOOPBACK, port=grpc_port or free_port(), server_memory_limit=memory_limit)
    rec.set_sinks(rr.FileSink(str(path)), sink, default_blueprint=default_blueprint())
    return rec, sink.uri


class Segments:
    """Rotates the file sink of `rec` every `segment_s` (see the module docstring)."""

    def __init__(self, rec, path: Path, segment_s: float, blueprints: BlueprintSource | None = None) -> None:
        self.rec, self.path, self.segment_s = rec, path, segment_s
        if blueprints is None:
            from rerun.recording_stream import get_application_id

            blueprints = BlueprintSource(get_application_id(recording=rec) or "splatpilot")
        self.blueprints = blueprints
        self.started = time.monotonic()
        self.k = 0
        while self.part(self.k + 1).exists():  # a restarted recorder goes on numbering
            self.k += 1

    def part(self, k: int) -> Path:
        return self.path.with_name(f"{self.path.stem}.part{k:04d}{self.path.suffix}")

    def maybe_rotate(self, writer: Recorder) -> Path | None:
        if self.segment_s <= 0 or time.monotonic() - self.started < self.segment_s:
            return None
        self.started = time.monotonic()
        writer.maybe_flush(force=True)
        self.k += 1
        closed = self.part(self.k)
        os.replace(self.path, closed)  # the sink keeps writing to the renamed file until replaced
        self.blueprints.save(self.rec, self.path)  # closes it (footer)
        writer.restyle()
        log.info("recorder: closed segment %s", closed.name)
        return closed


def _map_fetcher(node: ServiceNode, config: RecorderConfig, wanted: dict, wake: threading.Event,
                 stop: threading.Event, out: Inbox) -> None:
    """Fetch the map at start and whenever a version other than the last fetched is announced."""
    from shared.wire.mapwire import fetch_map

    have: int | None = None
    while not stop.is_set():
        want = wanted.get("version")
        if have is not None and (want is None or want == have):
            wake.wait(0.5)
            wake.clear()
            continue
        try:
            version, m = fetch_map(node, node.keys, timeout=config.map_timeout_s)
        except Exception as e:  # no map store yet, or it is restarting
            if stop.is_set():
                return
            log.info("recorder: map not fetched yet (%s); retrying", e)
            stop.wait(1.0)
            continue
        have = version
        wanted.setdefault("version", version)
        out.put(("map", (version, m)))
        log.info("recorder: map version %d, %d splats", version, len(m))


def main(config: RecorderConfig, stop: threading.Event | None = None) -> int:
    """Record until `stop` is set (or SIGINT/SIGTERM when run as the main thread)."""
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    path = Path(config.out).resolve()
    live = config.serve_web_port is not None
    blueprints = None if live else BlueprintSource(config.application_id)
    rec, grpc_url = open_recording(path, config.application_id, config.grpc_port if live else None,
                                   config.web_memory_limit, blueprints)
    web = None
    web_url = None
    web_error = None
    if live:
        try:
            web, web_url = start_web_viewer(config.serve_web_port, grpc_url)
            print(f"recorder: rerun live view at {web_url}", flush=True)
        except Exception as e:  # the recording goes on without a live view
            web_error = f"could not start the rerun web viewer: {e}"
            log.error("recorder: %s", web_error)
    writer = Recorder(rec, config)
    segments = Segments(rec, path, 0.0 if live else config.segment_s, blueprints)
    items = Inbox(config.max_queued)
    received = {t: 0 for t in TOPICS}
    wanted: dict[str, int] = {}
    wake = threading.Event()
    lock = threading.Lock()

    def enqueue(topic: str):
        def on_body(body: dict) -> None:
            with lock:
                received[topic] += 1
            items.offer(topic, body)
        return on_body

    def on_map_version(body: dict) -> None:
        enqueue("map.version")(body)
        v = body.get("version")
        if isinstance(v, int) and v != wanted.get("version"):
            wanted["version"] = v
            wake.set()

    def on_status(_body: dict) -> dict:
        with lock:
            got = dict(received)
        up = web is not None and web.poll() is None
        error = web_error
        if web is not None and not up:
            error = f"the rerun web viewer exited with status {web.returncode} (port taken?)"
        return {"path": str(path), "received": got, "logged": dict(writer.logged), "queued": items.qsize(),
                "dropped": dict(items.dropped),
                "map_version": writer.map_version, "n_splats_logged": writer.n_splats_logged,
                "errors": writer.errors, "web_url": web_url if up else None, "grpc_url": grpc_url,
                "web_error": error}

    keys = Keys(config.robot, config.prefix)
    cfg = zenoh_config(connect=config.connect or None, config_file=config.zenoh_config_file)
    fetch_stop = threading.Event()
    node = ServiceNode(SERVICE_NAME, keys, cfg)
    try:
        with node:
            node.subscribe(keys.sim_state, "sim.state", enqueue("sim.state"))
            node.subscribe(keys.ctrl_telemetry, "ctrl.telemetry", enqueue("ctrl.telemetry"))
            node.subscribe(keys.ctrl_goal_status, "ctrl.goal_status", enqueue("ctrl.goal_status"))
            node.subscribe(keys.map_version, "map.version", on_map_version)
            node.subscribe(keys.eig_directions, "eig.directions", enqueue("eig.directions"))
            node.subscribe(keys.sim_collision, "sim.collision", enqueue("sim.collision"))
            node.subscribe(keys.plan_path, "plan.path", enqueue("plan.path"))
            node.queryable(keys.recorder_status, on_status, kind="recorder.status")
            fetcher = threading.Thread(target=_map_fetcher, args=(node, config, wanted, wake, fetch_stop, items),
                                       name="recorder-map", daemon=True)
            fetcher.start()
            node.announce()
            print(f"recorder: ready, writing {path}", flush=True)
            while not stop.is_set():
                try:
                    topic, body = items.get(timeout=0.1)
                except queue.Empty:
                    writer.maybe_flush()
                    segments.maybe_rotate(writer)
                    continue
                writer.handle(topic, body)
                segments.maybe_rotate(writer)
            fetch_stop.set()
            wake.set()
        # the session is closed: nothing more arrives; write what is queued, then close the file
        fetcher.join(timeout=2.0)
        while True:
            try:
                topic, body = items.get_nowait()
            except queue.Empty:
                break
            writer.handle(topic, body)
    finally:
        try:
            stop_web_viewer(web)
        except Exception:
            log.exception("recorder: could not stop the rerun web viewer")
        t0 = time.perf_counter()
        writer.close()
        log.info("recorder: closed %s in %.2f s (%s; %d errors)", path, time.perf_counter() - t0,
                 ", ".join(f"{k} {v}" for k, v in writer.logged.items() if v), writer.errors)
    print(f"recorder: wrote {path}", flush=True)
    return 0
