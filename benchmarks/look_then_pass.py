"""Routes that looking can open (issue 32 item 3): look-then-pass against perception off, closed loop.

    python -m benchmarks.look_then_pass            # every case -> docs/experiments/look_then_pass/latest.json
    python -m benchmarks.look_then_pass --quick    # the side_gap case only (quick/latest.json)

A double integrator with the default backup-set filter and the path tracker flies from a start to
a goal on a BELIEF map (MapBelief: fixed means, a prior pos_var, shrunk by the Fisher of each view,
shared.perception.belief). Both rows look as they fly: every `obs_every` ticks a view along the
direction of motion updates the belief, and the route is replanned on the belief every `replan_every`
ticks and at every look, as the planner service does on map versions. The rows differ only in the
decision at the start:
- off: the belief route (shared.planning.path.Planner on the belief);
- look: shared.planning.lookpass.decide: direct, look-then-pass (fly to the viewpoint, look at the
  passage, replan on the belief as it has become), or fallback (the belief route).
Judged against the ground truth (the means: GroundTruthContact on the 1-sigma ellipsoids), at every
tick and at SUB points between ticks (exact flow). Cases (written before their first run):
- side_gap: a wall with a 0.8 m gap off to the side; the wall near the gap uncertain (sigma 0.15 m),
  closed on the prior, open on the means. Prediction: look_then_pass, reached in <= 0.8x off's time.
- indoor_500k_door: the indoor stand-in at 500K, from room (0, 0) to room (1, 0) through the door
  between them, its jambs uncertain (sigma 0.2 m: the door closed on the prior); the long way runs
  through two other rooms. Prediction: look_then_pass, <= 0.8x off's time.
- side_gap_deep_prior: the same with sigma 0.5 m: one view does not open it. Prediction: fallback,
  time ratio 1.0.
- side_gap_wrong_prediction: sigma 0.5 m and a predictor that (wrongly) says a view clears every
  variance: the robot goes to look, the passage stays closed, and it must take the long way
  (never the gap). Prediction: reached, 0 collisions, time ratio <= 1.3.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from benchmarks.provenance import RUN_COMMIT, machine
from benchmarks.results import archive_previous, latest
from shared.maps.scenes import make_scene
from shared.maps.splatmap import SplatMap
from shared.params import Params
from shared.perception.belief import MapBelief, ViewPredictor
from shared.perception.eig import ViewModel
from shared.planning.lookpass import APPROACH_M, LookDecision, Predict, decide, opens
from shared.planning.path import Plan, Planner
from shared.planning.tracker import PathTracker
from shared.safety.barrier import SafetyBarrier
from shared.safety.contact import GroundTruthContact
from shared.safety.dynamics import DoubleIntegrator3D
from shared.safety.filter import SafetyFilter
from shared.safety.spatial_index import SpatialIndex

MODEL = DoubleIntegrator3D()
DT = 0.05
SUB = 4  # points between two ticks at which the ground truth is judged
GOAL_TOL = 0.3  # [m]
MAX_LOOKS = 10  # the longest hold at the viewpoint, in views (decide's max_looks; the services' look_hold_s)
ARRIVED_M = 0.15  # at the viewpoint within this [m] (lookpass.decide's arrive_m)
VIEW = ViewModel()


@dataclass(frozen=True)
class Case:
    name: str
    scene: str
    sigma: float  # prior std-dev of the splats in `region` [m]
    region: tuple[float, float, float, float]  # x, y, half-width x, half-width y of the uncertain part [m]
    start: tuple[float, float]  # x, y (at the scene's fly height)
    goal: tuple[float, float]
    predictor: str = "fisher"  # "fisher" (shared.perception.belief) or "clears_all" (wrong on purpose)
    max_steps: int = 1200


SIDE_GAP = (0.0, 1.6, 0.5, 1.0)  # the wall's part within 1 m of the gap
INDOOR_DOOR = (4.338, 2.219, 0.4, 1.1)  # indoor_500k: the door between rooms (0, 0) and (1, 0), its jambs
CASES = (Case("side_gap", "side_gap", 0.15, SIDE_GAP, (-2.0, 0.0), (2.0, 0.0)),
         Case("indoor_500k_door", "indoor_500k", 0.2, INDOOR_DOOR, (2.8, 2.2), (5.9, 2.2), max_steps=2400),
         Case("side_gap_deep_prior", "side_gap", 0.5, SIDE_GAP, (-2.0, 0.0), (2.0, 0.0)),
         Case("side_gap_wrong_prediction", "side_gap", 0.5, SIDE_GAP, (-2.0, 0.0), (2.0, 0.0),
              predictor="clears_all"))


def prior(m: SplatMap, sigma: float, region: tuple[float, float, float, float]) -> np.ndarray:
    """pos_var [N]: sigma^2 for the splats above the floor within `region`, 1 cm^2 elsewhere."""
    mu = m.means.astype(np.float64)
    x, y, wx, wy = region
    near = (np.abs(mu[:, 0] - x) < wx) & (np.abs(mu[:, 1] - y) < wy) & (mu[:, 2] > 0.05)
    return np.where(near, sigma ** 2, 1e-4)


def clears_all(m: SplatMap, position: np.ndarray, yaw: float, n_views: int) -> np.ndarray:
    """A predictor that is wrong on purpose: any view clears every variance."""
    return np.zeros(len(m), dtype=np.float32)


def planner_factory(prm: Params, height: float) -> Callable[[SplatMap], Planner]:
    """Planners on maps that differ from the first only in pos_var share its index structure
    (SpatialIndex.updated: the same arrays as a rebuild), as the services do across map versions."""
    cache: dict[str, SpatialIndex] = {}

    def planner_for(m: SplatMap) -> Planner:
        ix = cache["index"].updated(m) if "index" in cache else SpatialIndex(m)
        cache["index"] = ix
        barrier = SafetyBarrier.from_index(ix, prm.eps, prm.beta, prm.r_v, prm.barrier_tol)
        return Planner(m, prm, barrier, height=height, grid_source=ix)
    return planner_for


def fly(belief: MapBelief, truth: GroundTruthContact, start: np.ndarray, goal: np.ndarray, prm: Params,
        planner_for: Callable[[SplatMap], Planner], decision: LookDecision | None, region: tuple[float, ...],
        max_steps: int = 1200, obs_every: int = 4, replan_every: int = 20,
        approach_m: float = APPROACH_M) -> dict[str, Any]:
    """One closed loop (module docstring); decision None: the off row. `region`: the passage
    (x, y, half-widths), where "through_gap" is read."""
    first = planner_for(belief.map)
    route: Plan | None = decision.route if decision is not None else first.plan(start, goal)
    if route is None or not route.ok:
        return {"reached": False, "collisions": 0, "t_goal_s": None, "reason": "no route", "looked": False,
                "through_gap": False, "replans": 0, "views_at_viewpoint": 0, "opened_on": ""}
    view_at = decision.viewpoint if decision is not None and decision.kind == "look_then_pass" else None
    x = np.concatenate([start, np.zeros(3)])
    tracker = PathTracker(route, prm)
    filt = SafetyFilter(MODEL, first.barrier, prm)
    lo_truth, lo_belief, contacts, looked, replans = math.inf, math.inf, 0, False, 0
    passed_through = False
    views_taken, held, opened_on = 0, False, ""  # views at the viewpoint; where the passage opened
    heading = np.array([1.0, 0.0, 0.0])

    def replan(p: np.ndarray, planner: Planner | None = None) -> None:
        nonlocal tracker, filt, replans
        planner = planner or planner_for(belief.map)
        plan = planner.plan(p, goal)
        filt = SafetyFilter(MODEL, planner.barrier, prm)  # the filter on the belief as it has become
        if plan.ok:
            tracker = PathTracker(plan, prm)
            replans += 1

    for k in range(max_steps):
        p = x[:3]
        if float(np.linalg.norm(p - goal)) <= GOAL_TOL:
            return {"reached": True, "collisions": contacts, "t_goal_s": k * DT, "looked": looked,
                    "replans": replans, "min_clearance_truth": lo_truth, "min_h_belief": lo_belief,
                    "through_gap": passed_through, "views_at_viewpoint": views_taken, "opened_on": opened_on}
        holding = False
        to_view = math.inf if view_at is None or looked else float(np.linalg.norm(p - view_at))
        if to_view <= max(approach_m, ARRIVED_M):
            assert decision is not None  # the camera at the passage (a double integrator's yaw is free)
            belief.observe_pose(p, float(decision.yaw))  # one view a tick, as at the viewpoint
            at_view = held or to_view < ARRIVED_M
            held |= at_view
            views_taken += int(at_view)
            now = planner_for(belief.map)
            if opens(now, decision.passage):  # open: through it from here, no stop if on the way
                looked, opened_on = True, "hold" if held else "approach"
                replan(p, now)
            elif at_view:  # at the viewpoint, still closed: hold (at most MAX_LOOKS views), then the belief's route
                holding = views_taken < MAX_LOOKS
                if not holding:
                    looked, opened_on = True, "not_opened"
                    replan(p, now)
        elif k and k % obs_every == 0:  # the camera along the direction of motion
            v = x[3:5]
            if float(np.hypot(*v)) > 0.05:
                heading = np.array([v[0], v[1], 0.0]) / float(np.hypot(*v))
            belief.observe_pose(p, math.atan2(heading[1], heading[0]))
            if k % replan_every == 0 and (view_at is None or looked):
                replan(p)
        u_ref = MODEL.brake(x, prm) if holding else tracker.step(MODEL, x).u_ref
        res = filt.step(x, u_ref, dt=DT)
        pts = np.array([MODEL.step(x, res.u, DT * j / SUB)[:3] for j in range(1, SUB + 1)])
        clear, _ = truth.clearance_batch(pts)
        lo_truth = min(lo_truth, float(clear.min()))
        contacts += int((clear < 0.0).any())
        lo_belief = min(lo_belief, float(res.h))
        x = MODEL.step(x, res.u, DT)
        passed_through |= bool(abs(x[0] - region[0]) < 0.1 and abs(x[1] - region[1]) < 0.6 * region[3])
    return {"reached": False, "collisions": contacts, "t_goal_s": None, "looked": looked, "replans": replans,
            "min_clearance_truth": lo_truth, "min_h_belief": lo_belief, "through_gap": passed_through,
            "views_at_viewpoint": views_taken, "opened_on": opened_on}


def run_case(case: Case, prm: Params | None = None, obs_every: int = 4, replan_every: int = 20,
             experiments: tuple[str, ...] = ("off", "look_stop", "look")) -> list[dict[str, Any]]:
    """The rows of one case (`obs_every` / `replan_every` in ticks; a large value turns the views
    along travel / the periodic replans off): off, look (the camera at the passage on the approach,
    through as soon as it opens) and look_stop (the views only at the viewpoint: approach_m 0, in
    the decision's cost too; the behaviour before the approach's views, for the ratio in one run)."""
    prm = prm or Params()
    scene = make_scene(case.scene)
    truth = GroundTruthContact(scene.map, prm.r_v)
    h = scene.fly_height
    start, goal = np.array([*case.start, h]), np.array([*case.goal, h])
    rows = []
    for experiment in experiments:
        planner_for = planner_factory(prm, h)
        belief = MapBelief(scene.map, prior(scene.map, case.sigma, case.region), view=VIEW)
        decision = None
        t0 = time.perf_counter()
        approach_m = 0.0 if experiment == "look_stop" else APPROACH_M
        if experiment != "off":
            predict: Predict = ViewPredictor(VIEW) if case.predictor == "fisher" else clears_all
            decision = decide(planner_for, belief.map, start, goal, predict, approach_m=approach_m, arrive_m=ARRIVED_M)
        decide_s = time.perf_counter() - t0
        out = fly(belief, truth, start, goal, prm, planner_for, decision, case.region, case.max_steps, obs_every,
                  replan_every, approach_m)
        rows.append({"scene": case.scene, "case": case.name, "experiment": experiment,
                     "plan_kind": decision.kind if decision is not None else
                     ("direct" if out.get("reason") != "no route" else "no_route"),
                     "decision": decision.summary() if decision is not None else None,
                     "sigma_prior": case.sigma, "predictor": case.predictor, "decide_s": decide_s, **out})
    off = next((r["t_goal_s"] for r in rows if r["experiment"] == "off"), None)
    for r in rows:
        r["t_goal_ratio_vs_off"] = (r["t_goal_s"] / off) if r["t_goal_s"] is not None and off else None
    return rows


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="the side_gap case only")
    ap.add_argument("--cases", nargs="*", default=None, help=f"a subset of {[c.name for c in CASES]}")
    args = ap.parse_args(argv)
    cases = [c for c in CASES if args.cases is None or c.name in args.cases]
    doc: dict[str, Any] = {"commit": RUN_COMMIT, "machine": machine(), "load_before": os.getloadavg(), "rows": []}
    for case in cases[:1] if args.quick else cases:
        rows = run_case(case)
        doc["rows"].extend(rows)
        for r in rows:
            print(f"{case.name:28s} {r['experiment']:9s} {r['plan_kind']:15s} reached {r['reached']} "
                  f"collisions {r['collisions']} t_goal {r['t_goal_s']} ratio {r['t_goal_ratio_vs_off']} "
                  f"through the gap {r['through_gap']} opened {r['opened_on']!r} "
                  f"views at the viewpoint {r['views_at_viewpoint']} decide {r['decide_s']:.2f} s", flush=True)
    doc["load_after"] = os.getloadavg()
    out = latest("look_then_pass", quick=args.quick)
    archive_previous(out)
    out.write_text(json.dumps(doc, indent=1, default=float))
    print(f"wrote {out}")
    return doc


if __name__ == "__main__":
    main()
