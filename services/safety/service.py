"""The safety-risk service: h_s, its derivatives and the safety row for every robot state.

    python -m services.safety --connect tcp/127.0.0.1:7447 --model double_integrator

Keeps the current map version and its spatial index (rebuilt off the hot path when a
`map.version` notice arrives, swapped in whole: a state is answered by one map version
only). For each `sim.state` it publishes `safety.terms`; it answers `safety.risk`
queries with r_min per waypoint (the perception mask's input).
"""

from __future__ import annotations

import logging
import os
import threading
import time
from dataclasses import dataclass
from typing import cast

import numpy as np

from services.common import (
    HoldEstimator,
    NodeConfig,
    background_thread,
    check_positive,
    follow_params,
    get_params,
    settle_heap,
)
from shared.params import Params
from shared.safety.backup_shield import shield_clear
from shared.safety.barrier import SafetyBarrier
from shared.safety.cbf import safety_terms
from shared.safety.dynamics import make_model
from shared.safety.filter import backup_rows_body
from shared.safety.interfaces import RelativeDegree2
from shared.safety.spatial_index import SpatialIndex
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.mapwire import fetch_map
from shared.wire.node import ServiceNode, retry_until_ready, run_on_event, stop_on_signals
from shared.wire.validate import epoch_of

log = logging.getLogger("splatpilot.safety")


def process_age_s() -> float | None:
    """Seconds since this process started (Linux /proc), None where that is not known."""
    try:
        with open("/proc/self/stat") as f:
            start_ticks = int(f.read().rsplit(")", 1)[1].split()[19])  # field 22: starttime
        with open("/proc/uptime") as f:
            uptime = float(f.read().split()[0])
        return uptime - start_ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


@dataclass(frozen=True)
class SafetyConfig(NodeConfig):  # connect, robot
    model: str = "double_integrator"
    height: float = 0.5  # unicycle sensing height [m]
    map_timeout_s: float = 60.0

    def __post_init__(self) -> None:
        check_positive(self, "map_timeout_s")


class _Current:
    """What one answer uses: a map version, its barrier and the parameters (immutable)."""

    def __init__(self, version: int, index: SpatialIndex, params: Params, params_version: int) -> None:
        self.version = version
        self.index = index
        self.params = params
        self.params_version = params_version
        self.barrier = SafetyBarrier.from_index(index, params.eps, params.beta, params.r_v, params.barrier_tol)
        # its own evaluator (and lock) for safety/risk queries: they never wait on the per-state path
        self.risk_barrier = SafetyBarrier.from_index(index, params.eps, params.beta, params.r_v, params.barrier_tol)


class SafetyService:
    def __init__(self, config: SafetyConfig, node: ServiceNode) -> None:
        self.config = config
        self.node = node
        self.keys = node.keys
        self.model = make_model(config.model, height=config.height)
        self.current: _Current | None = None
        self._lock = threading.Lock()  # serialises barrier use (its warm-start hint)
        self._risk_lock = threading.Lock()  # safety/risk queries, on their own barrier
        self._map_event = threading.Event()  # the loader thread's: a map version or parameters to apply
        self._wanted_version = 0
        self._map_wanted = False  # a new map version was announced (on_map_version)
        self._pending_lock = threading.Lock()
        self._pending_params: tuple[Params, int] | None = None  # the newest parameters not yet applied
        self.answered = 0
        self.hold = HoldEstimator()  # the simulator's period, from its states' t and stamps

    # -- map versions -------------------------------------------------------------------
    def load_map(self) -> None:
        """The current map version: its file mapped (shared.wire.mapwire.fetch_map) and its index (the
        structure mapped from the host's derived file, shared with the planner: shared_index);
        when only pos_var changed (the map store's belief updates) the index structure is kept and
        only its variance part recomputed (SpatialIndex.updated: the same arrays as a rebuild)."""
        from shared.maps.mapfile import default_map_dir
        from shared.safety.spatial_index import shared_index

        t0 = time.perf_counter()
        version, splat_map = fetch_map(self.node, self.keys, timeout=self.config.map_timeout_s)
        cur = self.current
        index = cur.index.updated(splat_map) if cur is not None else shared_index(splat_map, default_map_dir())
        kept = cur is not None and index.data is cur.index.data
        params, pv = (cur.params, cur.params_version) if cur else (Params(), 0)
        new = _Current(version, index, params, pv)
        # here, on the loader thread: the version's gradient front and level table (~10 ms at 500K), which
        # its first tick near a surface would otherwise pay (2-3 ms more than the next one's)
        new.barrier.warm_up()
        self.current = new  # one assignment: never half-applied
        log.info("safety: map version %d, %d splats, index cell %.3f m (%s in %.2f s)", version, len(splat_map),
                 index.cell, "structure kept" if kept else "built", time.perf_counter() - t0)

    def on_map_version(self, body: dict) -> None:
        v = int(body["version"])
        if self.current is None or v != self.current.version:
            self._wanted_version = v
            self._map_wanted = True
            self._map_event.set()

    def map_loader(self, stop: threading.Event) -> None:
        background_thread()  # loading a map never holds a CPU against the tick
        run_on_event(self._map_event, stop, self.update, lambda: "safety: map reload failed; keeping version "
                     f"{self.current.version if self.current else None}", log)

    def update(self) -> None:
        """The loader thread's work on each event: the announced map version (load_map), then the newest
        parameters (apply_params). Both make the next _Current from the current one on this one thread, so
        neither can drop the other's change (a map loaded beside a parameter change used to keep the old
        parameters), and both warm its barrier here, off the tick."""
        try:
            if self._map_wanted:
                self._map_wanted = False
                self.load_map()
        finally:
            self.apply_params()

    # -- parameters -----------------------------------------------------------------------
    def on_params(self, body: dict) -> None:
        """A parameter set from the bus: checked here, applied by the loader thread (apply_params), which
        builds its barrier and warms it (the level table the rounds would fill on the first ticks)."""
        cur = self.current
        version = int(body["version"])
        if cur is not None and version == cur.params_version:
            return
        try:
            params = Params().updated(**dict(body["params"]))
        except (ValueError, TypeError) as e:
            log.warning("safety: ignored params version %s: %s", body.get("version"), e)
            return
        with self._pending_lock:
            self._pending_params = (params, version)
        self._map_event.set()

    def apply_params(self) -> None:
        """The newest parameters from on_params, if any, as the current ones (once a map is loaded; until then
        they wait): a new _Current of the same map version, its barrier warmed before the one assignment."""
        cur = self.current
        if cur is None:
            return
        with self._pending_lock:
            pending, self._pending_params = self._pending_params, None
        if pending is None or pending[1] == cur.params_version:
            return
        new = _Current(cur.version, cur.index, pending[0], pending[1])
        new.barrier.warm_up()
        self.current = new

    # -- the hot path ---------------------------------------------------------------------
    def on_state(self, body: dict) -> None:
        terms = self.terms_body(body)
        if terms is not None:
            self.node.publish(self.keys.safety_terms, "safety.terms", terms,
                              express=True)  # the control loop waits on it: no batching delay
            self.answered += 1

    def terms_body(self, body: dict) -> dict | None:
        """The safety.terms of a sim.state body (None before a map is loaded)."""
        cur = self.current
        if cur is None:
            return None
        t0 = time.perf_counter()
        x = np.asarray(body["x"], dtype=np.float64)
        if x.shape != (self.model.n,):
            raise ValueError(f"sim.state x: expected {self.model.n} values for {self.model.name}, got {x.shape}")
        hold = self.hold.hold_s(body, 1.0 / cur.params.control_hz)
        with self._lock:  # the backup row evaluates the barrier along the stopping segment too
            terms = safety_terms(self.model, x, cur.barrier, cur.params)
            # whether the controller's answer needs the tick-to-tick shield: "clear" when it could not
            # replace any input of the box (shared.safety.backup_shield.shield_clear)
            clear = self.model.position_relative_degree == 1 or shield_clear(
                cast(RelativeDegree2, self.model), x, terms.mode, terms.h_bk, terms.h_cert, cur.barrier, cur.params,
                hold)
        bv, row, psi1 = terms.bv, terms.row, terms.psi1
        return {
            "stamp": int(body["stamp"]), "epoch": epoch_of(body), "t_wall_state": float(body.get("t_wall", 0.0)),
            "map_version": cur.version, "params_version": cur.params_version, "model": self.model.name,
            "x": x, "h": bv.h, "grad": bv.grad, "hess": bv.hess, "rho_min": bv.rho_min,
            "n_evaluated": bv.n_evaluated, "error_bound": bv.error_bound,
            "row_A": row.A, "row_b": row.b, "psi1": psi1, "safety_mode": terms.mode,
            "h_bk": terms.h_bk, "h_cert": terms.h_cert, "shield": "clear" if clear else "check", "hold_s": hold,
            # the backup set's further minima (and its stopping point): hard rows of the controller's QP
            **backup_rows_body(terms.extra, self.model.m),
            "compute_ms": (time.perf_counter() - t0) * 1e3,
        }

    def on_risk_query(self, body: dict) -> dict:
        cur = self.current
        if cur is None:
            raise RuntimeError("no map loaded yet")
        pts = np.asarray(body["points"], dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or not np.isfinite(pts).all():
            raise ValueError(f"points: expected finite [K, 3], got shape {list(pts.shape)}")
        with self._risk_lock:  # not the per-state lock; the kernel releases the GIL
            r_min = cur.risk_barrier.risk_min(pts)
        return {"r_min": r_min, "map_version": cur.version}


def main(config: SafetyConfig, stop: threading.Event | None = None) -> int:
    stop = stop_on_signals(stop)
    t_main, age_main = time.monotonic(), process_age_s()  # interpreter + imports before this
    with ServiceNode("safety", Keys(config.robot), zenoh_config(connect=config.connect)) as node:
        t_session = time.monotonic()
        svc = SafetyService(config, node)
        params = get_params(node)
        t_params = time.monotonic()
        # load_map warms every kernel before announcing (SafetyBarrier.warm_up): the first call compiles
        # it (numba), which on a busy machine can take longer than the supervisor's wait for the first terms
        retry_until_ready(svc.load_map, config.map_timeout_s, stop, "the map store", log)
        svc.terms_body({"stamp": 0, "x": np.asarray(svc.model.state_from(np.zeros(3), 0.0), dtype=np.float64)})
        t_map = time.monotonic()
        follow_params(node, svc.on_params, params)  # after the map: on_params needs it
        svc.apply_params()  # the initial set before the announce (the loader applies the ones after)
        node.subscribe(node.keys.map_version, "map.version", svc.on_map_version)
        node.subscribe(node.keys.sim_state, "sim.state", svc.on_state)
        node.queryable(node.keys.safety_risk, svc.on_risk_query, kind="safety.risk_query", reply_kind="safety.risk")
        loader = threading.Thread(target=svc.map_loader, args=(stop,), daemon=True)
        loader.start()
        settle_heap()  # the loop's GC passes scan only what the loop allocates
        node.announce()
        # the restart path, phase by phase (a restart's recovery: benchmarks/chaos.py)
        log.info("safety: ready %.2f s after main: session %.2f s, params %.2f s, map + index + warm-up %.2f s, "
                 "subscriptions %.2f s (interpreter + imports before main: %s)", time.monotonic() - t_main,
                 t_session - t_main, t_params - t_session, t_map - t_params, time.monotonic() - t_map,
                 "?" if age_main is None else f"{age_main:.2f} s")
        print(f"safety: ready (map version {svc.current.version})", flush=True)
        stop.wait()
    return 0
