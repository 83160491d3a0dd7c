"""The planner service: routes from the robot to its goal through the current belief map.

    python -m services.planner --connect tcp/127.0.0.1:7447 --model double_integrator
    python -m services.planner --robots r0,r1,r2 --site site --model drone   # a fleet's site planner

One process serves one robot (`--robot`) or, with `--robots`, every robot of a fleet on the site
map (`<prefix>/<site>/map/*`): one map, one index and one risk grid for all of them, a route and a
position per robot, each robot's requests on its own `plan/request` and its routes on its own
`plan/path`.

Answers `plan.request` queries {goal_id, goal [3], start [3]?} with a `plan.path` body and
publishes the same on `plan/path`: {goal_id, plan_version, map_version, params_version, ok,
reason, detail, points [K, 3], s [K], speed [K], h_min, plan_ms, grid_ms}. A route is what
shared.planning.path.Planner finds under the filter's own AV@R risk (eps, beta, r_v,
h_margin of the current parameters), checked against the exact barrier; `ok` false carries
the reason (goal_in_obstacle, no_path, ...) and the controller holds the robot.

Replans, and publishes the new version, when the map version changes and the route it
follows no longer passes the exact check (blocked) or is merely old (always: the belief may
have opened a shorter way), and when the controller asks again (it strayed or stalled).
Planning and risk-grid work run under one lock, a map swap under another (held for moments:
a version is swapped in at once, even while the first grid of a big map is being built; the
grid worker thread then updates the grid and replans); the sim state only updates the latest
known position.

Storms of parameter changes coalesce: each change swaps in a planner without a grid, and a grid
build in flight for a planner that has since been replaced is cancelled between two chunks of
rows (shared.planning.grid.BuildCancelled), so only the newest parameter set is built. A plan
request waits for at most the build in flight and its own (after PLAN_PATIENCE_S its build is
no longer cancelled: a route on a set one change old beats none). A goal outside the map's
bounds is answered at once, without waiting for a grid. The builds run off the heartbeat's
thread, in numba without the GIL: the heartbeat never stops during a build. Gauges in the
heartbeat: grid_builds, grid_cancelled, grid_building (1 while a build runs).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from services.common import ConfigError, NodeConfig, check_positive, follow_params, get_params
from services.planner.looks import Look, LookPlanner, PredictAt, check_hold_s, decision_fields, snapshot_planners
from shared.maps.mapfile import default_map_dir
from shared.maps.splatmap import SplatMap
from shared.params import Params
from shared.planning.grid import BuildCancelled, RiskGrid, update_risk_grid
from shared.planning.lazyfield import LazyRiskField
from shared.planning.lookpass import Predict
from shared.planning.path import Plan, Planner, PlanOptions
from shared.safety.barrier import SafetyBarrier
from shared.safety.dynamics import make_model
from shared.safety.spatial_index import SpatialIndex, shared_index
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.mapwire import fetch_map
from shared.wire.node import ServiceNode, retry_until_ready, run_on_event, stop_on_signals

log = logging.getLogger("splatpilot.planner")

MAX_ID_LEN = 64
PLAN_PATIENCE_S = 5.0  # a plan request's grid build is cancellable (superseded: start over) this long


@dataclass(frozen=True)
class PlannerConfig(NodeConfig):  # connect, robot
    model: str = "double_integrator"
    height: float = 0.5  # a planar model's height [m]
    map_timeout_s: float = 60.0
    robots: tuple[str, ...] = ()  # a site planner's robots (the map: the site's); () -> just `robot`
    prefix: str = "splatpilot"
    site: str | None = None  # with robots: the site whose map they share
    lazy_grid: bool = False  # the risk field evaluated only where the search goes (shared.planning.lazyfield)
    look_then_pass: bool = False  # decide new goals with shared.planning.lookpass (looks.py; entry: looking.py)
    look_hold_s: float = 4.0  # the longest hold at a viewpoint before the long way [s]
    look_view_period_s: float = 0.05  # a view's cost at the viewpoint in the decision (lookpass.decide's default)
    look_max_looks: int = 10  # the most views a look may count on

    def __post_init__(self) -> None:
        check_positive(self, "map_timeout_s", "look_view_period_s", "look_max_looks")
        check_hold_s(self.look_hold_s)

    @property
    def served(self) -> tuple[str, ...]:
        return self.robots or (self.robot,)


@dataclass
class _Active:
    goal_id: str
    goal: np.ndarray
    plan: Plan | None = None
    kind: str = "direct"  # the decision that made this goal's routes (services/planner/looks.py)
    decision: str = ""
    viewpoint: np.ndarray | None = None
    look: Look | None = None  # a look in progress: re-checked by the grid worker (_look_tick)


@dataclass
class _GridOf:
    """The last risk grid computed, and what it was computed for."""

    grid: RiskGrid | LazyRiskField
    var: np.ndarray  # the index's variance part (row order) it holds
    data: np.ndarray  # the index structure's rows (the same array object: the same geometry)
    params: Params
    h_free: float
    penalty: np.ndarray
    version: int


class PlannerService:
    """Two locks: `_lock` guards the swap of map, index, planner and parameters (held for
    moments), `_plan_lock` one plan or one risk-grid build / update at a time. A map version is
    swapped in at once, whatever a grid build is doing (at 6M splats the first grid takes a
    minute); the grid worker (`grid_worker`, its own thread) then brings the new planner's grid
    up to date, from the last grid where only pos_var changed (update_risk_grid, the same values
    as a rebuild), and replans the goal being followed. A plan request waits for that (the plan
    lock): every plan is made on its version's grid."""

    def __init__(self, config: PlannerConfig, node: ServiceNode, predict: Predict | PredictAt | None = None) -> None:
        if config.look_then_pass and predict is None:
            raise ConfigError("look_then_pass needs the view predictor: run python -m services.planner.looking")
        self.config = config
        self.node = node
        self.keys = node.keys  # the map's and the parameters' (a site planner: the site's)
        # each robot's plan/request, plan/path and sim/state
        self.robot_keys = ({r: Keys(r, config.prefix, config.site) for r in config.robots} if config.robots
                           else {config.robot: node.keys})
        self.model = make_model(config.model, height=config.height)
        self.planar = self.model.planar
        self.params = Params()
        self.params_version = 0
        self.map_version = -1
        self._index: SpatialIndex | None = None
        self._map: SplatMap | None = None
        self.planner: Planner | None = None
        self._lock = threading.Lock()  # swaps of map / index / planner / params (short)
        self._plan_lock = threading.Lock()  # one plan, grid build or grid update at a time
        self._map_event = threading.Event()
        self._grid_event = threading.Event()  # the grid worker: a planner may lack its grid
        self._grid_of: _GridOf | None = None
        self._replanned_version = -1
        self._deciding: dict[str, int] = {}  # each robot's latest new goal's decision (a newer one supersedes)
        # each robot's latest position (sim.state) and the goal it follows; one key per robot served
        # from the start, so Zenoh callbacks only assign values and a reader iterating them never
        # sees the dict change size
        self.positions: dict[str, np.ndarray | None] = dict.fromkeys(config.served)
        self.active: dict[str, _Active | None] = dict.fromkeys(config.served)
        self.plan_version = 0  # one counter for all robots: increasing for each of them
        self.counters = {"requests": 0, "plans": 0, "unreachable": 0, "replans_map": 0, "grid_updates": 0,
                         "grid_builds": 0, "grid_cancelled": 0, "grid_building": 0, "decisions_superseded": 0}
        self.looks = (LookPlanner(predict, config.look_hold_s, config.look_view_period_s, config.look_max_looks, node)
                      if config.look_then_pass and predict is not None else None)

    # -- map and parameters -------------------------------------------------------------
    def _rebuild(self) -> None:
        """Under the lock: a planner for the current map and parameters, without a grid (the grid
        worker updates or builds it)."""
        prm = self.params
        assert self._index is not None and self._map is not None
        barrier = SafetyBarrier.from_index(self._index, prm.eps, prm.beta, prm.r_v, prm.barrier_tol)
        self.planner = Planner(self._map, prm, barrier, height=self.config.height if self.planar else None,
                               grid_source=self._index, options=PlanOptions(lazy=self.config.lazy_grid))
        self._grid_event.set()

    def apply_map(self, version: int, splat_map: SplatMap, t0: float | None = None) -> None:
        """Swap in a map version (its index: the structure kept when only pos_var changed). The
        version in use again (a repeated map.version while it was loading) changes nothing: a
        second swap would drop the planner's grid and wait for its update once more."""
        if version == self.map_version:
            log.info("planner: map version %d already in use", version)
            return
        t0 = time.perf_counter() if t0 is None else t0
        old_index = self._index
        index = old_index.updated(splat_map) if old_index is not None else shared_index(splat_map, default_map_dir())
        kept = old_index is not None and index.data is old_index.data
        with self._lock:
            self._map, self._index, self.map_version = splat_map, index, version
            self._rebuild()
        log.info("planner: map version %d, %d splats (index %s, grid %s) in %.2f s", version, len(splat_map),
                 "kept" if kept else "built", "to update" if kept and self._grid_of is not None else "pending",
                 time.perf_counter() - t0)

    def load_map(self) -> None:
        t0 = time.perf_counter()
        version, splat_map = fetch_map(self.node, self.keys, timeout=self.config.map_timeout_s)
        self.apply_map(version, splat_map, t0)

    def ensure_grid(self, patience: float = math.inf, stop: threading.Event | None = None) -> bool:
        """Under the plan lock: the current planner's grid, updated from the last grid when only
        pos_var changed since, else built around the map and the robot (once it is seen). Whether
        the planner has its grid now: False also when a build was cancelled, because the planner
        was superseded (new parameters or a new map version) before `patience` (monotonic; after
        it the build runs to its end) or `stop` was set."""
        with self._lock:
            planner, index, version = self.planner, self._index, self.map_version
        if planner is None or index is None:
            return False

        def cancelled() -> bool:
            return (self.planner is not planner and time.monotonic() < patience) or (stop is not None and stop.is_set())

        try:
            return self._ensure_grid(planner, index, version, cancelled)
        except BuildCancelled:
            self.counters["grid_cancelled"] += 1
            log.info("planner: risk grid build of map version %d, params version %d superseded: cancelled",
                     version, self.params_version)
            return False
        finally:
            self.counters["grid_building"] = 0

    def _ensure_grid(self, planner: Planner, index: SpatialIndex, version: int, cancelled: Callable[[], bool]) -> bool:
        if planner.grid is not None:
            return True
        last, prm = self._grid_of, planner.params
        t0 = time.perf_counter()
        if (last is not None and last.data is index.data and last.params == prm and last.h_free == planner.h_free
                and last.grid.risk == (prm.eps, prm.beta, prm.r_v)):
            if isinstance(last.grid, LazyRiskField):  # the blocks the changed rows reach dropped, O(rows)
                g1: RiskGrid | LazyRiskField = last.grid.updated(index, last.var)
                planner.set_grid(g1)
            else:
                g1 = update_risk_grid(last.grid, index, last.var)
                planner.set_grid(g1, last.penalty if np.array_equal(g1.free, last.grid.free) else None)
            self.counters["grid_updates"] += 1
            log.info("planner: risk grid of map version %d updated in %.2f s (%d voxels recomputed)", version,
                     time.perf_counter() - t0, g1.recomputed)
        else:
            seen = [q for q in self.positions.values() if q is not None]
            if not seen:
                return False
            self.counters["grid_building"] = 1
            _, ms = planner.grid_for(np.stack(seen), cancelled=cancelled)
            self.counters["grid_builds"] += 1
            log.info("planner: risk grid of map version %d built in %.0f ms", version, ms)
        g = planner.grid
        assert g is not None
        self._grid_of = _GridOf(g, index.var, index.data, prm, planner.h_free, planner.penalty, version)
        return True

    def grid_worker(self, stop: threading.Event) -> None:
        """Keep the current planner's grid up to date (a new map version or parameters), then
        replan the goal being followed on it."""
        while not stop.is_set():
            self._grid_event.wait(0.2)  # (and a look every 0.2 s: the robot may be seen later)
            self._grid_event.clear()
            try:
                with self._plan_lock:
                    ready = self.ensure_grid(stop=stop)
                if ready and self._replanned_version != self.map_version:
                    version = self.map_version
                    if self._replanned_version >= 0:
                        self._replan_active(f"map version {version}")
                    self._replanned_version = version
                if ready and self.looks is not None:
                    self._look_tick()
            except Exception:
                log.exception("planner: risk grid update failed")
                stop.wait(1.0)

    def prebuild(self, wait_s: float = 0.0) -> None:
        """Build (or update) the risk grid now, waiting up to wait_s for the robot's position, so
        that a goal waits only for the search (the grid is the slow part: seconds at 500K splats)."""
        deadline = time.monotonic() + wait_s
        while all(q is None for q in self.positions.values()) and time.monotonic() < deadline:
            time.sleep(0.05)
        with self._plan_lock:
            self.ensure_grid()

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

    def on_state(self, body: dict, robot: str | None = None) -> None:
        x = np.asarray(body.get("x"), dtype=np.float64)
        if x.shape == (self.model.n,) and np.isfinite(x).all():
            robot = robot or self.config.robot
            if robot in self.positions:  # (only the robots served: the keys never change)
                self.positions[robot] = self.model.position(x).copy()

    # -- planning -------------------------------------------------------------------------
    def _plan(self, goal_id: str, start: np.ndarray, goal: np.ndarray, robot: str | None = None,
              asked: bool = False) -> dict | None:
        """A route for the goal, published; None only for a look that goes on (not `asked`). A new
        goal's look decision runs off the plan lock (below); RuntimeError when a newer goal of the
        robot came meanwhile (it supersedes this one: nothing is published)."""
        robot = robot or self.config.robot
        with self._plan_lock:
            if self.positions.get(robot) is None:
                self.positions[robot] = np.asarray(start, dtype=np.float64).copy()
            patience = time.monotonic() + PLAN_PATIENCE_S
            while True:  # the current version's grid (updated, or built here); superseded: the newer one
                with self._lock:
                    planner, map_version, params_version = self.planner, self.map_version, self.params_version
                    index = self._index
                if planner is None or index is None:
                    raise RuntimeError("no map loaded yet")
                if self.ensure_grid(patience) or planner is self.planner:
                    break
            act = self.active.get(robot)
            if self.looks is None or (act is not None and act.goal_id == goal_id):
                decided = self._decided(planner, map_version, goal_id, start, goal, robot, asked)
                return None if decided is None else self._publish(robot, goal_id, start, goal, map_version,
                                                                   params_version, *decided)
            self._deciding[robot] = ticket = self._deciding.get(robot, 0) + 1
            self.active[robot] = None  # the old goal's route is over: no replans of it meanwhile
        # a new goal's decision (seconds) on this snapshot of the belief, off the plan lock: map
        # versions swap in and their grids update meanwhile (looks.snapshot_planners: its own planners)
        d, look = self.looks.decide(snapshot_planners(planner, index), planner.map, start, goal, goal_id, map_version)
        log.info("planner: %s goal %s: %s: %s", robot, goal_id, d.kind, d.reason)
        with self._plan_lock:
            if self._deciding.get(robot) != ticket:
                self.counters["decisions_superseded"] += 1
                raise RuntimeError(f"goal {goal_id}: superseded by a newer goal of robot {robot} while deciding")
            if look is not None:
                look.checked_version = map_version  # a newer version is re-checked by the grid worker
            route = d.route if d.route is not None else snapshot_planners(planner, index)(planner.map).plan(start, goal)
            body = self._publish(robot, goal_id, start, goal, map_version, params_version, route,
                                 decision_fields(d.kind, d.reason, d.viewpoint, look), look)
            if map_version != self.map_version and self._replanned_version > map_version:
                self._replanned_version = map_version  # decided on an older version: the worker replans it
                self._grid_event.set()
        return body

    def _publish(self, robot: str, goal_id: str, start: np.ndarray, goal: np.ndarray, map_version: int,
                 params_version: int, plan: Plan, fields: dict[str, object], look: Look | None) -> dict:
        """Under the plan lock: the route becomes the robot's, published."""
        self.plan_version += 1
        body = {"goal_id": goal_id, "plan_version": self.plan_version, "map_version": map_version,
                "params_version": params_version, "start": start, "goal": goal, **plan.to_body(), **fields}
        vp = fields["viewpoint"]
        self.active[robot] = _Active(goal_id, goal.copy(), plan, str(fields["plan_kind"]), str(fields["decision"]),
                                     None if vp is None else np.asarray(vp, dtype=np.float64), look)
        self.counters["plans"] += 1
        self.counters["unreachable"] += not plan.ok
        log.info("planner: %s goal %s plan v%d %s (%.0f ms, grid %.0f ms)", robot, goal_id, body["plan_version"],
                 f"{plan.length:.1f} m" if plan.ok else f"{plan.reason}: {plan.detail}", plan.plan_ms, plan.grid_ms)
        self.node.publish(self.robot_keys[robot].plan_path, "plan.path", body)
        return body

    def on_request(self, body: dict, robot: str | None = None) -> dict:
        """plan.request of `robot` (default: the one robot served) -> plan.path body (also published)."""
        robot = robot or self.config.robot
        self.counters["requests"] += 1
        goal_id = body.get("goal_id")
        if not isinstance(goal_id, str) or not 0 < len(goal_id) <= MAX_ID_LEN:
            raise ValueError(f"goal_id: expected a string of 1..{MAX_ID_LEN} characters, got {goal_id!r}")
        goal = _point(body.get("goal"), "goal")
        start = _point(body["start"], "start") if body.get("start") is not None else self.positions.get(robot)
        if start is None:
            raise ValueError(f"start: not given and no state of robot {robot} seen yet")
        outside = self._outside_map(goal_id, start, goal, robot)
        if outside is not None:
            return outside
        body = self._plan(goal_id, start, goal, robot, asked=True)
        assert body is not None  # (asked: always a route)
        return body

    def _outside_map(self, goal_id: str, start: np.ndarray, goal: np.ndarray, robot: str) -> dict | None:
        """A goal outside the map's bounds (Planner.plan's own check, made before it needs a grid)
        answered at once, without the plan lock: a far goal never waits behind a grid build."""
        with self._lock:
            planner, index, map_version, params_version = (self.planner, self._index, self.map_version,
                                                           self.params_version)
        if planner is None or index is None:
            return None
        g = goal.copy()
        if planner.height is not None:
            g[2] = planner.height
        pad = planner.opt.pad
        if not (np.any(g < index.lo_all - pad) or np.any(g > index.hi_all + pad)):
            return None
        plan = planner.plan(start, goal)  # returns outside_map before it looks at the grid
        body = {"goal_id": goal_id, "plan_version": self.plan_version, "map_version": map_version,
                "params_version": params_version, "start": start, "goal": goal, **plan.to_body(),
                **decision_fields("direct", "", None, None)}
        self.counters["plans"] += 1
        self.counters["unreachable"] += 1
        log.info("planner: %s goal %s %s: %s", robot, goal_id, plan.reason, plan.detail)
        return body

    def _replan_active(self, why: str) -> None:
        """After a map change: a new route for the goal each robot follows, from where it is."""
        for robot, act in list(self.active.items()):
            pos = self.positions.get(robot)
            if act is None or pos is None or act.plan is None or not act.plan.ok or act.look is not None:
                continue  # (a look in progress is re-checked by _look_tick)
            self.counters["replans_map"] += 1
            log.info("planner: replanning %s goal %s (%s)", robot, act.goal_id, why)
            try:
                self._plan(act.goal_id, pos, act.goal, robot)
            except Exception:
                log.exception("planner: replan of %s goal %s failed", robot, act.goal_id)


    # -- look-then-pass (services/planner/looks.py) ---------------------------------------
    def _decided(self, planner: Planner, map_version: int, goal_id: str, start: np.ndarray, goal: np.ndarray,
                 robot: str, asked: bool) -> tuple[Plan, dict[str, object], Look | None] | None:
        """Under the plan lock, for a goal already decided (or without looks): (the route, its decision
        fields, the look that goes on); None while a look goes on and nobody asked (module looks.py)."""
        same = self.active.get(robot)
        if self.looks is None or same is None:
            return planner.plan(start, goal), decision_fields("direct", "", None, None), None
        if same.look is None:  # a replan of a decided goal: an ordinary plan, the same kind
            return planner.plan(start, goal), decision_fields(same.kind, same.decision, same.viewpoint, None), None
        look = same.look
        look.checked_version = map_version
        over = self.looks.after_look(look, planner, start, goal, asked)
        if over is not None:
            log.info("planner: %s goal %s look over: %s", robot, goal_id, over[1]["decision"])
            return over[0], over[1], None
        if not asked:
            return None
        # asked while flying to the viewpoint (strayed, stalled): the route there again, the same look
        return (planner.plan(start, look.viewpoint),
                decision_fields("look_then_pass", look.decision.reason, look.viewpoint, look), look)

    def _look_tick(self) -> None:
        """The grid worker's: re-check each look in progress that is due (looks.LookPlanner.due)."""
        assert self.looks is not None
        for robot, act in list(self.active.items()):
            pos = self.positions.get(robot)
            if act is None or act.look is None or pos is None or not self.looks.due(act.look, pos, self.map_version):
                continue
            try:
                self._plan(act.goal_id, pos, act.goal, robot)
            except Exception:
                log.exception("planner: look re-check of %s goal %s failed", robot, act.goal_id)


def _point(value: object, what: str) -> np.ndarray:
    p = np.asarray(value, dtype=np.float64) if isinstance(value, (list, tuple, np.ndarray)) else np.empty(0)
    if p.shape != (3,) or not np.isfinite(p).all() or np.abs(p).max() > 1e5:
        raise ValueError(f"{what}: expected 3 finite coordinates (|x| <= 1e5 m), got {value!r}")
    return p


def main(config: PlannerConfig, stop: threading.Event | None = None,
         predict: Predict | PredictAt | None = None) -> int:
    stop = stop_on_signals(stop)
    home = Keys(config.site, config.prefix, config.site) if config.robots and config.site else Keys(config.robot)
    with ServiceNode("planner", home, zenoh_config(connect=config.connect)) as node:
        svc = PlannerService(config, node, predict)
        for name in ("grid_builds", "grid_cancelled", "grid_building"):
            node.gauges[name] = lambda n=name: svc.counters[n]
        if svc.looks is not None:
            for name in svc.looks.counters:
                node.gauges[name] = lambda n=name: svc.looks.counters[n]  # type: ignore[union-attr]
        params = get_params(node)
        if params is not None:
            svc.on_params(params)
        retry_until_ready(svc.load_map, config.map_timeout_s, stop, "the map store", log)
        follow_params(node, svc.on_params, None)
        node.subscribe(node.keys.map_version, "map.version", svc.on_map_version)
        for robot, keys in svc.robot_keys.items():
            # the monitor stream (~20 Hz): a route starts from a recent position, not from each state
            node.subscribe(keys.sim_state_slow, "sim.state", lambda body, r=robot: svc.on_state(body, r))
            node.queryable(keys.plan_request, lambda body, r=robot: svc.on_request(body, r), kind="plan.request",
                           reply_kind="plan.path")
        loader = threading.Thread(target=svc.map_loader, args=(stop,), daemon=True)
        loader.start()
        threading.Thread(target=svc.grid_worker, args=(stop,), daemon=True,
                         name="grid").start()  # the first grid once the robot is seen, then each version's
        node.announce()
        print(f"planner: ready (map version {svc.map_version}, robots {','.join(config.served)})", flush=True)
        while not stop.wait(1.0):
            pass
    return 0

