"""The site safety service: the map row and the inter-robot rows for every robot of a fleet.

    python -m services.fleet_safety --connect tcp/10.231.0.1:7447 --robots r0,r1,r2 --site site

One process for the site instead of one safety service per robot: the map is fetched once
(`<prefix>/<site>/map/query`), one index and one barrier serve every robot (rebuilt on the loader thread when a new site
map version is announced, e.g. after fused observations), and it sees every
robot's `sim/state`, which is what the pair rows need. For each state of robot i it publishes
`<prefix>/<i>/safety/terms` with the usual fields (the map's backup row, as services.safety)
and the pair rows against the other robots (pair_A [K, m], pair_b, pair_h, pair_n, pair_lower,
pair_robots, and pair_p / pair_v: the other robots' states, for the give-way rule). A
neighbour's age is the wall time since its state's stamp (the hosts share a clock: one
machine here, NTP/PTP across machines) plus one control period; older than t_free it is
held frozen (docs/design/fleet.md: why that is safe in the star topology).

When this service cannot hear a robot's host (a partition), that robot gets no terms and its
controller brakes within safety_max_age_s; the others are answered as before, with the
unheard robot frozen where it was last seen, inflated by the staleness margin.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from typing import cast

import numpy as np

from services.common import HoldEstimator
from shared.params import Params
from shared.safety.backup_shield import shield_clear
from shared.safety.barrier import SafetyBarrier
from shared.safety.cbf import safety_terms
from shared.safety.dynamics import make_model
from shared.safety.filter import backup_rows_body
from shared.safety.fleet import T_FREE_S, Neighbour, accel_bound, pair_rows
from shared.safety.interfaces import RelativeDegree2
from shared.safety.spatial_index import SpatialIndex
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.mapwire import fetch_map
from shared.wire.node import ServiceNode, retry_until_ready, run_on_event, stop_on_signals
from shared.wire.validate import epoch_of

log = logging.getLogger("splatpilot.fleet_safety")


@dataclass(frozen=True)
class FleetSafetyConfig:
    robots: tuple[str, ...]
    connect: list[str] = field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    prefix: str = "splatpilot"
    site: str = "site"
    model: str = "drone"
    rate_hz: float = 50.0  # the robots' control rate: one period is added to every neighbour's age
    t_free_s: float = T_FREE_S
    map_timeout_s: float = 60.0

    def __post_init__(self) -> None:
        if not self.robots or len(set(self.robots)) != len(self.robots):
            raise ValueError(f"robots: expected distinct ids, got {list(self.robots)}")
        if not (self.rate_hz > 0 and self.t_free_s > 0):
            raise ValueError("rate_hz and t_free_s: expected positive numbers")


def priority(robot: str) -> tuple[int, str]:
    """Lower sorts first (has priority): r2 before r10."""
    digits = "".join(c for c in robot if c.isdigit())
    return (int(digits) if digits else 1 << 30, robot)


class FleetSafetyService:
    def __init__(self, config: FleetSafetyConfig, node: ServiceNode) -> None:
        self.config = config
        self.node = node
        self.model = make_model(config.model)
        if self.model.position_relative_degree != 2:
            raise ValueError(f"model: the pair rows need a relative-degree-2 model, got {config.model!r}")
        self.params = Params()
        self.keys = {r: Keys(r, config.prefix, config.site) for r in config.robots}
        self._latest: dict[str, tuple[np.ndarray, float]] = {}  # robot -> (x, t_wall of its state)
        self._lock = threading.Lock()
        self.barrier: SafetyBarrier | None = None
        self.map_version = -1
        self._map_event = threading.Event()
        self.answered = 0
        # robot -> its newest state not answered yet, in arrival order: the Zenoh callback only
        # stores it, one worker answers them. An older unanswered state of the same robot is
        # replaced (superseded): under load the service answers fewer states, never stale ones
        # (it once answered every state in its callback, fell 1-8 s behind at 8 robots, and every
        # term came too late for its controller)
        self._pending: dict[str, dict] = {}
        self._pending_cv = threading.Condition()
        self.superseded = 0
        # per robot, its simulator's period from its own states (t, stamp, epoch): the hold the
        # controller's tick-to-tick shield is checked for (as services.safety)
        self.holds = {r: HoldEstimator() for r in config.robots}

    def load_map(self) -> None:
        version, splat_map = fetch_map(self.node, self.node.keys, timeout=self.config.map_timeout_s)
        index = SpatialIndex(splat_map)
        p = self.params
        barrier = SafetyBarrier.from_index(index, p.eps, p.beta, p.r_v, p.barrier_tol)
        # every kernel, the gradient front and the level table, here (on the loader thread after the first
        # version), not on the version's first tick near a surface; a first compile outlasts the stall rule
        warm_s = barrier.warm_up()
        with self._lock:  # one state is answered with one map version
            self.barrier, self.map_version = barrier, version
        log.info("fleet_safety: map version %d, %d splats, %d robots (kernels warm in %.2f s)", version,
                 len(splat_map), len(self.keys), warm_s)

    def on_map_version(self, body: dict) -> None:
        """A new site map version (observations fused): reloaded on the loader thread, swapped whole."""
        if int(body["version"]) != self.map_version:
            self._map_event.set()

    def map_loader(self, stop: threading.Event) -> None:
        run_on_event(self._map_event, stop, self.load_map,
                     lambda: f"fleet_safety: map reload failed; keeping version {self.map_version}", log)

    def neighbours(self, robot: str, now: float) -> list[Neighbour]:
        out = []
        abar = accel_bound(self.params)
        dt = 1.0 / self.config.rate_hz
        for other, (x, t_wall) in list(self._latest.items()):
            if other == robot:
                continue
            m = cast(RelativeDegree2, self.model)
            out.append(Neighbour(other, m.position(x).copy(), m.position_velocity(x).copy(), self.params.r_v,
                                 max(0.0, now - t_wall) + dt, abar))
        return out

    def on_state(self, robot: str, body: dict) -> None:
        """A robot's state (Zenoh thread): the newest position of that neighbour, and the state to answer."""
        if self.barrier is None:
            return
        x = np.asarray(body["x"], dtype=np.float64)
        if x.shape != (self.model.n,):
            raise ValueError(f"sim.state x: expected {self.model.n} values, got {x.shape}")
        body["x"] = x
        self._latest[robot] = (x, float(body.get("t_wall", time.time())))
        with self._pending_cv:
            if self._pending.pop(robot, None) is not None:
                self.superseded += 1
            self._pending[robot] = body  # at the end: robots are answered in the order their states came
            self._pending_cv.notify()

    def answer_pending(self, stop: threading.Event) -> None:
        """The worker: answer the oldest pending state (each robot's newest) until stop."""
        while not stop.is_set():
            with self._pending_cv:
                if not self._pending_cv.wait_for(lambda: bool(self._pending), 0.2):
                    continue
                robot = next(iter(self._pending))
                body = self._pending.pop(robot)
            try:
                self.answer(robot, body)
            except Exception:  # one bad state or a closing session: logged, the others still answered
                if stop.is_set():
                    return
                log.exception("fleet_safety: answering %s's state %s failed", robot, body.get("stamp"))

    def pending(self) -> int:
        with self._pending_cv:
            return len(self._pending)

    def answer(self, robot: str, body: dict) -> None:
        """Publish the terms of one robot's state (terms_body)."""
        self.node.publish(self.keys[robot].safety_terms, "safety.terms", self.terms_body(robot, body), express=True)
        self.answered += 1

    def terms_body(self, robot: str, body: dict) -> dict:
        """The safety.terms of one robot's state: the map row, the tick-to-tick shield's flag for it
        (`shield`, `h_bk`, `h_cert`, `hold_s`: as services.safety) and the pair rows against the others."""
        t0 = time.perf_counter()
        x = body["x"]
        t_wall = float(body.get("t_wall", time.time()))
        prm = self.params
        hold = self.holds[robot].hold_s(body, 1.0 / prm.control_hz)
        model = cast(RelativeDegree2, self.model)
        with self._lock:  # the barrier keeps a warm-start hint; a reload swaps barrier and version together
            barrier = self.barrier
            if barrier is None:
                raise RuntimeError("no site map loaded yet")
            terms = safety_terms(self.model, x, barrier, prm)
            # "clear" only where the shield could not replace any input of the box (shield_clear)
            clear = shield_clear(model, x, terms.mode, terms.h_bk, terms.h_cert, barrier, prm, hold)
            version = self.map_version
        nbs = self.neighbours(robot, time.time())
        prs = pair_rows(cast(RelativeDegree2, self.model), x, prm.r_v, nbs, prm, self.config.t_free_s)
        m = self.model.m
        bv, row = terms.bv, terms.row
        mine = priority(robot)
        by_id = {nb.robot: nb for nb in nbs}
        return {
            "stamp": int(body["stamp"]), "epoch": epoch_of(body),
            "t_wall_state": t_wall, "map_version": version,
            "params_version": 0, "model": self.model.name, "x": x, "h": bv.h, "grad": bv.grad,
            "hess": bv.hess, "rho_min": bv.rho_min, "n_evaluated": bv.n_evaluated, "error_bound": bv.error_bound,
            "row_A": row.A, "row_b": row.b, "psi1": terms.psi1, "safety_mode": terms.mode,
            "h_bk": terms.h_bk, "h_cert": terms.h_cert, "shield": "clear" if clear else "check", "hold_s": hold,
            **backup_rows_body(terms.extra, m),  # the backup set's further rows, hard as the map row
            "pair_A": np.array([p.row.A for p in prs]).reshape(len(prs), m),
            "pair_b": np.array([p.row.b for p in prs], dtype=np.float64),
            "pair_h": np.array([p.row.h for p in prs], dtype=np.float64),
            "pair_n": np.array([p.normal for p in prs]).reshape(len(prs), 3),
            "pair_lower": [priority(p.robot) < mine for p in prs],
            "pair_robots": [p.robot for p in prs], "pair_modes": [p.mode for p in prs],
            # the neighbours' states as heard, for the give-way rule (shared.safety.fleet.give_way)
            "pair_p": np.array([by_id[p.robot].position for p in prs], dtype=np.float64).reshape(len(prs), 3),
            "pair_v": np.array([by_id[p.robot].velocity for p in prs], dtype=np.float64).reshape(len(prs), 3),
            "h_pair_min": min((p.row.h for p in prs), default=None),
            "compute_ms": (time.perf_counter() - t0) * 1e3,
        }


def main(config: FleetSafetyConfig, stop: threading.Event | None = None) -> int:
    stop = stop_on_signals(stop)
    with ServiceNode("fleet_safety", Keys(config.site, config.prefix, config.site),
                     zenoh_config(connect=config.connect)) as node:
        svc = FleetSafetyService(config, node)
        retry_until_ready(svc.load_map, config.map_timeout_s, stop, "the site map store", log)
        node.subscribe(node.keys.map_version, "map.version", svc.on_map_version)
        threading.Thread(target=svc.map_loader, args=(stop,), daemon=True, name="map-loader").start()
        for r, k in svc.keys.items():
            node.subscribe(k.sim_state, "sim.state", lambda body, r=r: svc.on_state(r, body))
        node.gauges["pending"] = svc.pending
        node.gauges["superseded"] = lambda: svc.superseded
        worker = threading.Thread(target=svc.answer_pending, args=(stop,), daemon=True, name="answer")
        worker.start()
        node.announce()
        print(f"fleet_safety: ready (map version {svc.map_version}, robots {','.join(config.robots)})", flush=True)
        stop.wait()
        worker.join(2.0)
    return 0
