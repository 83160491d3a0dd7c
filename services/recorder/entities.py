"""What the recorder logs to rerun: the entities, their styles and timelines, and the writer
that turns message bodies into rerun log calls (`Recorder`, on one RecordingStream; no transport).

The service (service.py) hands it the bodies of `sim.state`, `ctrl.telemetry`, `ctrl.goal_status`,
`map.version`, `eig.directions`, `sim.collision` and `plan.path` (and the fetched map), one thread;
it logs them as (with `default_blueprint`, the layout every file opens with):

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
    world/plan              LineStrips3D  the planner's newest route (events/plan: versions, no-route reasons,
                                          plan_kind and the decision's words)
    world/viewpoint         Points3D   a look-then-pass route's viewpoint (services/planner/looks.py)
    barrier/h_s, h_pi, h_eta           Scalars (from ctrl.telemetry)
    qp/delta_pi, delta_eta, lambda_s, lambda_pi, lambda_eta, qp_ms   Scalars
    timing/latency_ms, ctrl_ms, safety_ms, state_hop_ms, handoff_ms, tick_ms  Scalars
    ctrl/status             TextLog    the QP / watchdog status, when it changes
    events/goal, events/map TextLog    goal status changes, map versions

Timelines: "tick" (sequence = the state stamp) and "time" (duration = simulated time t
of that state [s]); rows sent with rr.log also get rerun's "log_time". Messages without a stamp (goal
status, map versions) take the latest state's tick and time.

The per-tick series (robot position, scalars) are buffered (`_Columns`) and sent with
`send_columns` every 0.5 s, which costs a list append per value instead of an `rr.log` call;
rows then carry "tick" and "time" but no "log_time".
"""

from __future__ import annotations

import logging
import math
import time
from typing import Any

import numpy as np

from services.recorder.config import COLOR_MODES, RecorderConfig
from shared.maps.splatmap import SH_C0

log = logging.getLogger("splatpilot.recorder")

BARRIER_FIELDS = ("h_s", "h_pi", "h_eta")
QP_FIELDS = ("delta_pi", "delta_eta", "lambda_s", "lambda_pi", "lambda_eta", "qp_ms")
TIMING_FIELDS = ("latency_ms", "ctrl_ms", "safety_ms", "state_hop_ms", "handoff_ms", "tick_ms")
TOPICS = ("sim.state", "ctrl.telemetry", "ctrl.goal_status", "map.version", "eig.directions", "sim.collision",
          "plan.path", "map")

_GOAL_COLORS = {"active": (230, 50, 50), "reached": (40, 200, 80)}
_ROBOT_COLOR = (60, 120, 255)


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
        # the decision (issue 32 item 4: services/planner/looks.py): its kind, its words, the viewpoint
        kind = body.get("plan_kind") if body.get("plan_kind") in ("direct", "look_then_pass", "fallback") else None
        words = str(body.get("decision") or "")[:300]
        vp = _vec3(body.get("viewpoint"))
        if body.get("ok") and pts.ndim == 2 and len(pts) >= 2 and pts.shape[1] == 3 and np.isfinite(pts).all():
            self._log("world/plan", rr.LineStrips3D([pts[::2]], colors=[(250, 190, 40)], radii=0.015,
                                                     labels=[f"plan v{version}" + (f" ({kind})" if kind else "")]))
            length = float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())
            self._log("events/plan", rr.TextLog(f"plan v{version} for goal {body.get('goal_id')}: "
                                                f"{len(pts)} samples, {length:.1f} m"
                                                + (f", {kind}" if kind else "") + (f": {words}" if words else "")))
            if vp is not None:
                look = body.get("look") if isinstance(body.get("look"), dict) else {}
                hold = " (hold and look here)" if look else ""
                self._log("world/viewpoint", rr.Points3D([vp], colors=[(80, 200, 255)], radii=0.08,
                                                         labels=[f"viewpoint{hold}"]))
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
