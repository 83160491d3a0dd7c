"""The perception service: risk-aware EIG and the information directions d_pi, d_eta.

    python -m services.eig --connect tcp/127.0.0.1:7447 --model unicycle [--backend fisher|proxy]

Inputs: `sim.state` (the latest is kept), `ctrl.goal_status` (the active goal), `map.version`
(the map is fetched again and the field rebuilt off the hot path, then swapped in whole:
one update uses one map version only) and `params` (beta1, beta2, eig_hz).

At `params.eig_hz`, for the latest state:
  1. the planned path: K straight-line waypoints from the robot to the active goal, cut at
     `horizon_m` (the mask is a local, safety-critical region); no active goal: a path of
     `lookahead_m` ahead along the heading;
  2. r_min per waypoint: a get on `safety/risk` (kind "safety.risk_query" {points[K,3]},
     reply "safety.risk" {r_min[K], map_version}); no answer -> nothing is published this
     cycle (the controller drops stale directions and keeps safety);
  3. the mask (eq. 8-10, shared.perception.eig.risk_mask with params.beta1, beta2);
  4. shared.perception.eig.info_directions on the field (Fisher EIG, or the authors' proxy);
  5. publishes `eig/directions` (kind "eig.directions"):
       {stamp (of the state used), map_version, risk_map_version, t_wall, t_wall_state,
        d_pi[3], d_eta[3], grad_norm, eig, dI_dtheta, n_masked, n_waypoints, compute_ms,
        backend, n_prior_views, nbv_position[3]?, nbv_yaw?}
     (nbv_* only when --nbv-every N > 0: every N-th update, the best of a small candidate set).

Fisher prior (FisherRF's H_prior, the views the robot has taken): the current view is added
to the prior (all splats, not only the masked ones: the mask moves with the path) before
the directions are computed, whenever the robot has moved more than `prior_move_m` or
turned more than `prior_turn_rad` since the last view added (and at the first update), so
the EIG around splats already seen drops and d_pi / d_eta point to unseen ones. A new map
version with the same geometry (means, quats, scales, opacities, SH DC: the map store's
observation fusion changes only pos_var) keeps the prior; another geometry rebuilds it, in
the loader thread, from the kept poses (the last `max_prior_views`). The proxy backend has
no prior (its sigma is the map's pos_var, which the map store's fusion lowers).

Query `eig/predict` (services/eig/predict.py): the Fisher of one candidate view on this
service's map, for the looking planner's look decision.

Model: perception needs a heading. With the double integrator the service announces,
logs once why, and idles (it publishes nothing and does not fetch the map), so one graph
file serves both models; with `--predict` it loads the map and answers eig/predict only.
Malformed inputs are dropped and logged (rate-limited); a failing update is logged and the
next one tried.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass

import numpy as np

from services.common import NodeConfig, follow_params, get_params
from services.eig.local_field import LocalFisherField
from services.eig.predict import PredictAnswer
from shared.maps.splatmap import SplatMap
from shared.params import Params
from shared.perception.eig import FisherPrior, ProxyEIG, ViewModel, info_directions, mask_radii, next_best_view
from shared.safety.contact import CentreIndex
from shared.safety.dynamics import make_model
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.mapwire import fetch_map
from shared.wire.node import ServiceNode, retry_until_ready, run_on_event, stop_on_signals

log = logging.getLogger("splatpilot.eig")

BACKENDS = ("fisher", "proxy")


@dataclass(frozen=True)
class EigConfig(NodeConfig):  # connect, robot
    model: str = "double_integrator"
    height: float = 0.5  # unicycle sensing height [m]
    backend: str = "fisher"  # "fisher" | "proxy"
    width: int = 64  # rendered view [px]
    image_height: int = 48
    fov_x_deg: float = 60.0
    far: float = 8.0  # render range [m]
    n_waypoints: int = 10
    horizon_m: float = 3.0  # the path to the goal is cut at this length [m]
    lookahead_m: float = 1.0  # path ahead along the heading when there is no active goal [m]
    prior_move_m: float = 0.25  # add the current view to the prior after moving this far [m]
    prior_turn_rad: float = 0.35  # ... or turning this much [rad]
    max_prior_views: int = 64  # poses kept to rebuild the prior on a new map version
    nbv_every: int = 0  # every N-th update also the next-best view (0: never)
    risk_timeout_s: float = 0.5
    map_timeout_s: float = 60.0
    predict: bool = False  # answer eig/predict also where the model has no heading (it loads the map for it)

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ValueError(f"backend: expected one of {list(BACKENDS)}, got {self.backend!r}")
        if self.n_waypoints < 2:
            raise ValueError(f"n_waypoints: expected at least 2, got {self.n_waypoints}")
        for name in ("horizon_m", "lookahead_m", "prior_move_m", "prior_turn_rad", "risk_timeout_s", "far"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: expected a positive number, got {v}")
        if self.width < 1 or self.image_height < 1 or not 0 < self.fov_x_deg < 180:
            raise ValueError(f"width, image_height >= 1 px and fov_x_deg in (0, 180) expected, got {self.width}, "
                             f"{self.image_height}, {self.fov_x_deg}")
        if self.nbv_every < 0 or self.max_prior_views < 1:
            raise ValueError("nbv_every >= 0 and max_prior_views >= 1 expected")


def planned_path(position: np.ndarray, yaw: float, goal: np.ndarray | None, n: int, horizon_m: float,
                 lookahead_m: float) -> np.ndarray:
    """[n, 3] straight-line waypoints from `position` towards `goal` (cut at horizon_m), or
    lookahead_m ahead along the heading `yaw` without a goal; all at the robot's height."""
    p = np.asarray(position, dtype=np.float64).reshape(3)
    if goal is not None:
        g = np.asarray(goal, dtype=np.float64).reshape(3).copy()
        g[2] = p[2]
        d = g - p
        L = float(np.linalg.norm(d))
        end = p + d * min(1.0, horizon_m / L) if L > 1e-9 else p.copy()
    else:
        end = p + lookahead_m * np.array([math.cos(yaw), math.sin(yaw), 0.0])
    return np.linspace(p, end, n)


GEOMETRY = ("means", "quats", "log_scales", "opacity_logits", "sh_dc")  # what the Fisher depends on


def _same_array(a: np.ndarray, b: np.ndarray) -> bool:
    """Bitwise equal; at once when both are the same array (versions of one mapped base file)."""
    return a is b or np.array_equal(a, b)


class _Field:
    """An EIG field and how many of EigService.poses its prior holds (shared by map versions
    whose geometry is the same: the map store's fusion changes only pos_var)."""

    def __init__(self, field, n_poses: int) -> None:
        self.field = field
        self.n_poses = n_poses


class _Current:
    """One map version and what is derived from it (swapped in whole).

    Nothing of the map is copied whole: the map is the host's map file (memory-mapped), the
    mask's lookup is the barrier's index structure (shared.safety.contact.CentreIndex: the
    derived file safety and the planner map) and the Fisher field holds only the splats the
    robot's views can render (services.eig.local_field.LocalFisherField)."""

    def __init__(self, version: int, m: SplatMap, cfg: EigConfig, view: ViewModel,
                 poses: list[tuple[np.ndarray, float]], n_poses: int, previous: _Current | None = None) -> None:
        self.version = version
        self.map = m
        same = previous is not None and all(_same_array(getattr(m, a), getattr(previous.map, a)) for a in GEOMETRY)
        self.index = previous.index if same and previous is not None else CentreIndex(m)
        if cfg.backend == "fisher":
            if same and previous is not None:  # the Fisher prior does not depend on pos_var: keep it (and its views)
                self.prior = previous.prior
            else:
                f = LocalFisherField(m, view=view)
                for p, y in poses:
                    f.add_view(view.camera(p, y))
                self.prior = _Field(f, n_poses)
        else:
            self.prior = _Field(ProxyEIG.from_map(m), n_poses)  # sigma = sqrt(pos_var): rebuilt
        self.rebuilt = not same
        # the first version of this geometry: eig/predict's Fisher holds for it on (services/eig/predict.py)
        self.geometry_since: int = previous.geometry_since if same and previous is not None else version

    def risk_mask(self, waypoints: np.ndarray, r_min: np.ndarray, beta1: float, beta2: float) -> np.ndarray:
        """shared.perception.eig.risk_mask on this map (bool [N], the same predicate), its
        candidates from the index structure instead of a KD-tree of its own."""
        wp = np.asarray(waypoints, dtype=np.float64).reshape(-1, 3)
        rm = np.asarray(r_min, dtype=np.float64).reshape(-1)
        if rm.shape != (wp.shape[0],):
            raise ValueError(f"r_min: expected {wp.shape[0]} values (one per waypoint), got {rm.shape[0]}")
        if not (beta1 > 0 and beta2 >= 0):
            raise ValueError(f"beta1, beta2: expected beta1 > 0 and beta2 >= 0, got {beta1}, {beta2}")
        out = np.zeros(len(self.map), dtype=bool)
        for p, r in zip(wp, mask_radii(rm, beta1, beta2)):
            cand = self.index.within(p, r * (1 + 1e-9) + 1e-12)
            if len(cand):
                d2 = ((np.asarray(self.map.means[cand], dtype=np.float64) - p) ** 2).sum(1)
                out[cand[d2 <= r * r]] = True
        return out

    @property
    def field(self):
        return self.prior.field

    @property
    def n_poses(self) -> int:
        return self.prior.n_poses

    @n_poses.setter
    def n_poses(self, value: int) -> None:
        self.prior.n_poses = value


class EigService:
    def __init__(self, config: EigConfig, node: ServiceNode) -> None:
        self.config = config
        self.node = node
        self.keys = node.keys
        self.model = make_model(config.model, height=config.height)
        self.has_heading = self.model.heading(np.zeros(self.model.n)) is not None
        self.view = ViewModel(width=config.width, height=config.image_height, fov_x_deg=config.fov_x_deg,
                              far=config.far)
        self.params = Params()
        self.params_version = 0
        self.current: _Current | None = None
        self.poses: list[tuple[np.ndarray, float]] = []  # views added to the prior (compute thread appends)
        self.poses_dropped = 0  # poses dropped off the front of the list (max_prior_views)
        self._lock = threading.Lock()
        self._state: dict | None = None
        self._goal: np.ndarray | None = None
        self._goal_id: str | None = None
        self._map_event = threading.Event()
        self._last_done_stamp: int | None = None
        self._last_warn: dict[str, float] = {}
        self.counters = {"published": 0, "skipped_no_risk": 0, "failed": 0, "bad_inputs": 0, "prior_views": 0}

    def _warn(self, what: str, msg: str, *args) -> None:
        now = time.monotonic()
        if now - self._last_warn.get(what, -math.inf) >= 5.0:
            self._last_warn[what] = now
            log.warning("eig: " + msg, *args)

    # -- inputs (Zenoh threads; never raise) ------------------------------------------------
    def on_state(self, body: dict) -> None:
        try:
            x = np.asarray(body["x"], dtype=np.float64).reshape(-1)
            stamp = int(body["stamp"])
            if x.shape != (self.model.n,) or not np.isfinite(x).all():
                raise ValueError(f"x: expected {self.model.n} finite values for {self.model.name}, got {x.shape}")
        except (ValueError, TypeError, KeyError) as e:
            self.counters["bad_inputs"] += 1
            self._warn("state", "dropped a sim.state: %s", e)
            return
        self._state = {"x": x, "stamp": stamp, "t_wall": float(body.get("t_wall") or 0.0)}

    def on_goal_status(self, body: dict) -> None:
        try:
            gid, status = str(body["id"]), str(body["status"])
            if status == "active":
                pos = np.asarray(body["position"], dtype=np.float64).reshape(-1)
                if pos.shape != (3,) or not np.isfinite(pos).all():
                    raise ValueError(f"position: expected 3 finite numbers, got {body.get('position')!r}")
                self._goal, self._goal_id = pos, gid
            elif gid == self._goal_id:
                self._goal, self._goal_id = None, None
        except (ValueError, TypeError, KeyError) as e:
            self.counters["bad_inputs"] += 1
            self._warn("goal", "dropped a ctrl.goal_status: %s", e)

    def on_params(self, body: dict) -> None:
        try:
            if int(body["version"]) == self.params_version:
                return
            self.params = Params().updated(**dict(body["params"]))
            self.params_version = int(body["version"])
        except (ValueError, TypeError, KeyError) as e:
            self._warn("params", "ignored params version %s: %s", body.get("version"), e)

    def on_map_version(self, body: dict) -> None:
        try:
            v = int(body["version"])
        except (ValueError, TypeError, KeyError) as e:
            self._warn("map", "dropped a map.version: %s", e)
            return
        if self.current is None or v != self.current.version:
            self._map_event.set()

    # -- the map ------------------------------------------------------------------------
    def load_map(self) -> None:
        version, m = fetch_map(self.node, self.keys, timeout=self.config.map_timeout_s)
        with self._lock:
            poses = list(self.poses)
            base = self.poses_dropped
        t0 = time.perf_counter()
        cur = _Current(version, m, self.config, self.view, poses, base + len(poses), previous=self.current)
        self.current = cur  # one assignment: never half-applied
        log.info("eig: map version %d, %d splats, %s field %s (%d prior views) in %.2f s", version, len(m),
                 self.config.backend, "built" if cur.rebuilt else "kept (same geometry)",
                 getattr(cur.field, "n_views", 0), time.perf_counter() - t0)

    def map_loader(self, stop: threading.Event) -> None:
        run_on_event(self._map_event, stop, self.load_map, lambda: "eig: map reload failed; keeping version "
                     f"{self.current.version if self.current else None}", log)

    # -- one update (the compute thread) -------------------------------------------------
    def _catch_up_prior(self, cur: _Current) -> None:
        """Add the poses taken after `cur`'s prior was built (a map swap races the compute thread)."""
        if not isinstance(cur.field, FisherPrior):
            return
        with self._lock:
            total = self.poses_dropped + len(self.poses)
            k = min(total - cur.n_poses, len(self.poses))
            missing = self.poses[len(self.poses) - k:] if k > 0 else []
        for p, y in missing:
            cur.field.add_view(self.view.camera(p, y))
        cur.n_poses = total

    def _maybe_add_view(self, cur: _Current, position: np.ndarray, yaw: float) -> bool:
        if not isinstance(cur.field, FisherPrior):
            return False
        if self.poses:
            p_last, y_last = self.poses[-1]
            moved = float(np.linalg.norm(position - p_last))
            turned = abs(math.remainder(yaw - y_last, 2 * math.pi))
            if moved <= self.config.prior_move_m and turned <= self.config.prior_turn_rad:
                return False
        cur.field.add_view(self.view.camera(position, yaw))
        with self._lock:
            self.poses.append((position.copy(), float(yaw)))
            if len(self.poses) > self.config.max_prior_views:
                self.poses.pop(0)
                self.poses_dropped += 1
            cur.n_poses = self.poses_dropped + len(self.poses)
        self.counters["prior_views"] += 1
        return True

    def update(self) -> dict | None:
        """Compute and publish the directions for the latest state; the body, or None."""
        cur, state = self.current, self._state
        if cur is None or state is None or not self.has_heading:
            return None
        if state["stamp"] == self._last_done_stamp:
            return None
        t0 = time.perf_counter()
        prm, cfg = self.params, self.config
        x = state["x"]
        position = self.model.position(x)
        eta = self.model.heading(x)
        yaw = math.atan2(eta[1], eta[0])
        wps = planned_path(position, yaw, self._goal, cfg.n_waypoints, cfg.horizon_m, cfg.lookahead_m)
        replies = self.node.get(self.keys.safety_risk, "safety.risk_query", {"points": wps},
                                timeout=cfg.risk_timeout_s, reply_kind="safety.risk")
        good = [r for r in replies if r.get("ok") is True]
        if not good:
            self.counters["skipped_no_risk"] += 1
            self._warn("risk", "no r_min from the safety service (%s); nothing published",
                       replies[0].get("error") if replies else "no reply")
            return None
        r_min = np.asarray(good[0]["r_min"], dtype=np.float64).reshape(-1)
        if r_min.shape != (len(wps),) or not np.isfinite(r_min).all():
            self.counters["bad_inputs"] += 1
            self._warn("risk", "safety.risk: expected %d finite r_min, got %s", len(wps), r_min.shape)
            return None
        self._catch_up_prior(cur)
        added = self._maybe_add_view(cur, position, yaw)
        mask = cur.risk_mask(wps, r_min, prm.beta1, prm.beta2)
        fisher = cfg.backend == "fisher"
        dirs = info_directions(cur.field, position, yaw, mask, **({} if fisher else {"step_pos": 0.05,
                                                                                        "step_yaw": 0.01}))
        body = {"stamp": state["stamp"], "map_version": cur.version,
                "risk_map_version": int(good[0].get("map_version", -1)), "t_wall": time.time(),
                "t_wall_state": state["t_wall"], "d_pi": dirs.d_pi, "d_eta": dirs.d_eta,
                "grad_norm": dirs.grad_norm, "eig": dirs.eig, "dI_dtheta": dirs.dI_dtheta,
                "n_masked": dirs.n_masked, "n_waypoints": len(wps), "backend": dirs.backend,
                "n_prior_views": getattr(cur.field, "n_views", 0), "prior_view_added": added,
                "timings_ms": {k: v * 1e3 for k, v in dirs.timings.items()}}
        n = self.counters["published"] + 1
        if cfg.nbv_every and n % cfg.nbv_every == 0 and dirs.n_masked:
            nbv = next_best_view(cur.field, position, yaw, mask, radius=0.5, n_positions=4, n_headings=4)
            body["nbv_position"], body["nbv_yaw"] = nbv.position, nbv.yaw
        body["compute_ms"] = (time.perf_counter() - t0) * 1e3
        self.node.publish(self.keys.eig_directions, "eig.directions", body)
        self._last_done_stamp = state["stamp"]
        self.counters["published"] += 1
        return body

    def run(self, stop: threading.Event) -> None:
        next_t = time.monotonic()
        while not stop.is_set():
            try:
                self.update()
            except Exception:
                self.counters["failed"] += 1
                log.exception("eig: update failed")
            period = 1.0 / self.params.eig_hz
            next_t = max(next_t + period, time.monotonic())
            stop.wait(max(0.0, next_t - time.monotonic()))


def main(config: EigConfig, stop: threading.Event | None = None) -> int:
    stop = stop_on_signals(stop)
    with ServiceNode("eig", Keys(config.robot), zenoh_config(connect=config.connect)) as node:
        svc = EigService(config, node)
        predict = PredictAnswer(lambda: None if svc.current is None else
                                (svc.current.version, svc.current.geometry_since, svc.current.map), svc._map_event.set)
        if not svc.has_heading and not config.predict:
            log.warning("eig: model %r has no heading; the perception barriers need one, so this service "
                        "publishes nothing (run the graph with model=unicycle for perception)", config.model)
            node.announce()
            print(f"eig: idle (model {config.model} has no heading)", flush=True)
            stop.wait()
            return 0
        params = get_params(node)
        retry_until_ready(svc.load_map, config.map_timeout_s, stop, "the map store", log)
        follow_params(node, svc.on_params, params)
        node.subscribe(node.keys.map_version, "map.version", svc.on_map_version)
        node.queryable(node.keys.eig_predict, predict, kind="eig.predict")
        for name in predict.counters:
            node.gauges[name] = lambda n=name: predict.counters[n]
        if not svc.has_heading:  # --predict: the map and eig/predict only (no directions without a heading)
            threading.Thread(target=svc.map_loader, args=(stop,), daemon=True).start()
            node.announce()
            print(f"eig: ready (map version {svc.current.version}, eig/predict only: model {config.model} has "
                  "no heading)", flush=True)
            stop.wait()
            return 0
        node.subscribe(node.keys.ctrl_goal_status, "ctrl.goal_status", svc.on_goal_status)
        node.subscribe(node.keys.sim_state, "sim.state", svc.on_state)
        loader = threading.Thread(target=svc.map_loader, args=(stop,), daemon=True)
        loader.start()
        node.announce()
        print(f"eig: ready (map version {svc.current.version}, backend {config.backend})", flush=True)
        svc.run(stop)
    return 0
