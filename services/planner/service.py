"""The planner service: routes from the robot to its goal through the current belief map.

    python -m services.planner --connect tcp/127.0.0.1:7447 --model double_integrator

Answers `plan.request` queries {goal_id, goal [3], start [3]?} with a `plan.path` body and
publishes the same on `plan/path`: {goal_id, plan_version, map_version, params_version, ok,
reason, detail, points [K, 3], s [K], speed [K], h_min, plan_ms, grid_ms}. A route is what
shared.planning.path.Planner finds under the filter's own AV@R risk (eps, beta, r_v,
h_margin of the current parameters), checked against the exact barrier; `ok` false carries
the reason (goal_in_obstacle, no_path, ...) and the controller holds the robot.

Replans, and publishes the new version, when the map version changes and the route it
follows no longer passes the exact check (blocked) or is merely old (always: the belief may
have opened a shorter way), and when the controller asks again (it strayed or stalled).
Planning runs under one lock; the sim state only updates the latest known position.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from services.common import follow_params, get_params
from shared.maps.mapfile import default_map_dir
from shared.maps.splatmap import SplatMap
from shared.params import Params
from shared.planning.grid import update_risk_grid
from shared.planning.path import Plan, Planner
from shared.safety.barrier import SafetyBarrier, SpatialIndex, shared_index
from shared.safety.dynamics import make_model
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.mapwire import fetch_map
from shared.wire.node import ServiceNode, retry_until_ready, run_on_event, stop_on_signals

log = logging.getLogger("splatpilot.planner")

MAX_ID_LEN = 64


@dataclass(frozen=True)
class PlannerConfig:
    connect: list[str] = field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    robot: str = "r0"
    model: str = "double_integrator"
    height: float = 0.5  # a planar model's height [m]
    map_timeout_s: float = 60.0


@dataclass
class _Active:
    goal_id: str
    goal: np.ndarray
    plan: Plan | None = None


class PlannerService:
    def __init__(self, config: PlannerConfig, node: ServiceNode) -> None:
        self.config = config
        self.node = node
        self.keys = node.keys
        self.model = make_model(config.model, height=config.height)
        self.planar = bool(getattr(self.model, "planar", False))
        self.params = Params()
        self.params_version = 0
        self.map_version = -1
        self._index: SpatialIndex | None = None
        self._map: SplatMap | None = None
        self.planner: Planner | None = None
        self._lock = threading.Lock()  # one plan at a time; map and params swaps under it too
        self._map_event = threading.Event()
        self._position: np.ndarray | None = None
        self.active: _Active | None = None
        self.plan_version = 0
        self.counters = {"requests": 0, "plans": 0, "unreachable": 0, "replans_map": 0, "grid_updates": 0}

    # -- map and parameters -------------------------------------------------------------
    def _rebuild(self, previous: tuple[SpatialIndex, Planner] | None = None) -> None:
        """Under the lock: a planner for the current map and parameters (grid built lazily).

        `previous`: the index and planner of the map version before, when only pos_var changed
        (the same index structure): its grid is updated where a variance changed
        (shared.planning.grid.update_risk_grid, equal to a rebuild) instead of rebuilt."""
        prm = self.params
        assert self._index is not None and self._map is not None
        barrier = SafetyBarrier.from_index(self._index, prm.eps, prm.beta, prm.r_v, prm.barrier_tol)
        planner = Planner(self._map, prm, barrier, height=self.config.height if self.planar else None,
                          grid_source=self._index)
        if previous is not None:
            old_index, old = previous
            g = old.grid
            if (g is not None and old_index.data is self._index.data and old.params == prm
                    and g.risk == (prm.eps, prm.beta, prm.r_v) and g.h_free == planner.h_free):
                g1 = update_risk_grid(g, self._index, old_index.var)
                planner.set_grid(g1, old.penalty if np.array_equal(g1.free, g.free) else None)
                self.counters["grid_updates"] += 1
        self.planner = planner

    def load_map(self) -> None:
        t0 = time.perf_counter()
        version, splat_map = fetch_map(self.node, self.keys, timeout=self.config.map_timeout_s)
        old_index, old_planner = self._index, self.planner
        index = old_index.updated(splat_map) if old_index is not None else shared_index(splat_map, default_map_dir())
        kept = old_index is not None and index.data is old_index.data
        with self._lock:
            self._map, self._index, self.map_version = splat_map, index, version
            self._rebuild((old_index, old_planner) if kept and old_index is not None and old_planner else None)
        log.info("planner: map version %d, %d splats (index %s, grid %s) in %.2f s", version, len(splat_map),
                 "kept" if kept else "built", "updated" if self.planner and self.planner.grid else "pending",
                 time.perf_counter() - t0)
        self._replan_active(f"map version {version}")
        self.prebuild()

    def prebuild(self, wait_s: float = 0.0) -> None:
        """Build the risk grid around the robot's height now, so that a goal waits only for the
        search (the grid is the slow part: seconds at 500K splats; once per map version)."""
        deadline = time.monotonic() + wait_s
        while self._position is None and time.monotonic() < deadline:
            time.sleep(0.05)
        pos = self._position
        if pos is None:
            return
        with self._lock:
            if self.planner is None:
                return
            _, ms = self.planner.grid_for(pos[None, :])
        if ms:
            log.info("planner: risk grid built in %.0f ms", ms)

    def on_map_version(self, body: dict) -> None:
        v = body.get("version")
        if isinstance(v, int) and not isinstance(v, bool) and v != self.map_version:
            self._map_event.set()

    def map_loader(self, stop: threading.Event) -> None:
        run_on_event(self._map_event, stop, self.load_map,
                     lambda: f"planner: map reload failed; keeping version {self.map_version}", log)

    def on_params(self, body: dict) -> None:
        if int(body["version"]) == self.params_version:
            return
        try:
            params = Params().updated(**dict(body["params"]))
        except (ValueError, TypeError) as e:
            log.warning("planner: ignored params version %s: %s", body.get("version"), e)
            return
        with self._lock:
            self.params, self.params_version = params, int(body["version"])
            if self._index is not None:
                self._rebuild()

    def on_state(self, body: dict) -> None:
        x = np.asarray(body.get("x"), dtype=np.float64)
        if x.shape == (self.model.n,) and np.isfinite(x).all():
            self._position = self.model.position(x).copy()

    # -- planning -------------------------------------------------------------------------
    def _plan(self, goal_id: str, start: np.ndarray, goal: np.ndarray) -> dict:
        with self._lock:
            if self.planner is None:
                raise RuntimeError("no map loaded yet")
            plan = self.planner.plan(start, goal)
            self.plan_version += 1
            body = {"goal_id": goal_id, "plan_version": self.plan_version, "map_version": self.map_version,
                    "params_version": self.params_version, "start": start, "goal": goal, **plan.to_body()}
            self.active = _Active(goal_id, goal.copy(), plan)
        self.counters["plans"] += 1
        self.counters["unreachable"] += not plan.ok
        log.info("planner: goal %s plan v%d %s (%.0f ms, grid %.0f ms)", goal_id, body["plan_version"],
                 f"{plan.length:.1f} m" if plan.ok else f"{plan.reason}: {plan.detail}", plan.plan_ms, plan.grid_ms)
        self.node.publish(self.keys.plan_path, "plan.path", body)
        return body

    def on_request(self, body: dict) -> dict:
        """plan.request -> plan.path body (also published)."""
        self.counters["requests"] += 1
        goal_id = body.get("goal_id")
        if not isinstance(goal_id, str) or not 0 < len(goal_id) <= MAX_ID_LEN:
            raise ValueError(f"goal_id: expected a string of 1..{MAX_ID_LEN} characters, got {goal_id!r}")
        goal = _point(body.get("goal"), "goal")
        start = _point(body["start"], "start") if body.get("start") is not None else self._position
        if start is None:
            raise ValueError("start: not given and no robot state seen yet")
        return self._plan(goal_id, start, goal)

    def _replan_active(self, why: str) -> None:
        """After a map change: a new route for the goal being followed, from where the robot is."""
        act, pos = self.active, self._position
        if act is None or pos is None or act.plan is None or not act.plan.ok:
            return
        self.counters["replans_map"] += 1
        log.info("planner: replanning goal %s (%s)", act.goal_id, why)
        try:
            self._plan(act.goal_id, pos, act.goal)
        except Exception:
            log.exception("planner: replan of goal %s failed", act.goal_id)


def _point(value: object, what: str) -> np.ndarray:
    p = np.asarray(value, dtype=np.float64) if isinstance(value, (list, tuple, np.ndarray)) else np.empty(0)
    if p.shape != (3,) or not np.isfinite(p).all() or np.abs(p).max() > 1e5:
        raise ValueError(f"{what}: expected 3 finite coordinates (|x| <= 1e5 m), got {value!r}")
    return p


def main(config: PlannerConfig, stop: threading.Event | None = None) -> int:
    stop = stop_on_signals(stop)
    with ServiceNode("planner", Keys(config.robot), zenoh_config(connect=config.connect)) as node:
        svc = PlannerService(config, node)
        params = get_params(node)
        if params is not None:
            svc.on_params(params)
        retry_until_ready(svc.load_map, config.map_timeout_s, stop, "the map store", log)
        follow_params(node, svc.on_params, None)
        node.subscribe(node.keys.map_version, "map.version", svc.on_map_version)
        node.subscribe(node.keys.sim_state, "sim.state", svc.on_state)
        node.queryable(node.keys.plan_request, svc.on_request, kind="plan.request", reply_kind="plan.path")
        loader = threading.Thread(target=svc.map_loader, args=(stop,), daemon=True)
        loader.start()
        threading.Thread(target=svc.prebuild, args=(max(config.map_timeout_s, 300.0),), daemon=True,
                         name="grid").start()  # once the robot is seen (big maps: the simulator starts late)
        node.announce()
        print(f"planner: ready (map version {svc.map_version})", flush=True)
        while not stop.wait(1.0):
            pass
    return 0

