"""The planner service's look-then-pass (issue 32 items 3 and 4, through the services).

`python -m services.planner.looking` (the planner with look-then-pass on; looking.py gives it the
predictor, and with it torch: the plain planner stays without) decides each NEW goal with
shared.planning.lookpass.decide on the belief map the planner holds (the map store's current
version): direct (the belief route), fallback (the belief route, with the reason), or
look_then_pass: the route to the viewpoint, and in the plan.path body `look` {viewpoint [3], yaw,
n_looks, hold_s}. The prediction is the Fisher of a view, the eig service's (a get on eig/predict
per (map version, pose): services/planner/predicting.py, services/eig/predict.py; the map store's
observation camera), and the pos_var after n views from it computed here; when the eig service
gives none, the prediction is unavailable and the decision a fallback with that reason (never a
look on a guess). (A local Predict, e.g. shared.perception.belief.ViewPredictor, is still taken
as it is: the in-process tests.)

The look itself is the ordinary observation path: the controller holds the robot at the viewpoint
(braking) and aims the camera at the passage (ctrl.cmd look_yaw), the simulator renders that view,
the map store fuses it (a new map version), the planner reloads it. The planner re-checks the
passage on every version and on a clock (LookWatch.due, from its grid worker):
- at the viewpoint, an ordinary plan from where the robot is on the map as it has become: when
  it goes through the passage (within PASSAGE_NEAR_M of a passage sample), the look is over
  (plan_kind look_then_pass, "opened");
- `hold_s` after the robot arrived without that, or the controller asking again while it holds
  (its own hold timed out): that ordinary plan, plan_kind "fallback" with the reason (the long
  way: the belief route never enters a passage the belief keeps closed).
On the way only the exact h_s at the passage samples is checked (no search): when it reaches the
free level (the camera saw the passage) the same ordinary plan may end the look early.
Every route is an ordinary plan of the planner, checked on its own map; the filter is the last line.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from shared.maps.splatmap import SplatMap
from shared.planning.lazyfield import LazyRiskField
from shared.planning.lookpass import LookDecision, PlannerFor, Predict, decide
from shared.planning.path import Plan, Planner
from shared.safety.barrier import SafetyBarrier
from shared.safety.spatial_index import SpatialIndex
from shared.wire.node import ServiceNode

MAX_DECISION_LEN = 300  # characters of the decision's words in a plan.path body
ARRIVED_M = 0.25  # the robot is at the viewpoint within this [m] (the controller holds within the same)
PASSAGE_NEAR_M = 0.3  # a route this near a passage sample goes through the passage [m]


class PredictUnavailable(RuntimeError):
    """No prediction of a view could be had (the eig service did not answer, or not usably)."""


@runtime_checkable
class PredictAt(Protocol):
    """A predictor bound per decision to the service's node and the belief's map version."""

    def at(self, node: ServiceNode, map_version: int) -> Predict: ...


@dataclass
class Look:
    """A look in progress for one robot's goal."""

    goal_id: str
    decision: LookDecision
    hold_s: float
    t_arrived: float | None = None  # monotonic, when the robot was first seen at the viewpoint
    checked_version: int = -1  # the map version whose passage was last checked

    @property
    def viewpoint(self) -> np.ndarray:  # [3]
        assert self.decision.viewpoint is not None
        return self.decision.viewpoint

    def body(self) -> dict[str, object]:
        return {"viewpoint": [float(v) for v in self.viewpoint], "yaw": float(self.decision.yaw),
                "n_looks": int(self.decision.n_looks), "hold_s": float(self.hold_s)}


def decision_fields(kind: str, decision: str, viewpoint: np.ndarray | None, look: Look | None) -> dict[str, object]:
    """What a plan.path body says about the decision (item 4: telemetry, dashboard, recordings)."""
    return {"plan_kind": kind, "decision": decision[:MAX_DECISION_LEN],
            "viewpoint": None if viewpoint is None else [float(v) for v in viewpoint],
            "look": None if look is None else look.body()}


class LookPlanner:
    """The decision for a new goal, and the re-check of a look in progress (module docstring)."""

    def __init__(self, predict: Predict | PredictAt, hold_s: float, view_period_s: float, max_looks: int,
                 node: ServiceNode | None = None) -> None:
        self.predict = predict  # (belief, position, yaw, n) -> pos_var after n views, or one per (node, version)
        self.node = node
        self.hold_s = float(hold_s)
        self.view_period_s = float(view_period_s)
        self.max_looks = int(max_looks)
        self.counters = {"looks": 0, "look_passes": 0, "look_fallbacks": 0, "predict_unavailable": 0}

    def decide(self, planner_for: PlannerFor, belief: SplatMap, start: np.ndarray, goal: np.ndarray,
               goal_id: str, map_version: int = -1) -> tuple[LookDecision, Look | None]:
        predict = self.predict
        if isinstance(predict, PredictAt):
            if self.node is None:
                raise RuntimeError("LookPlanner: a per-version predictor needs the service's node")
            predict = predict.at(self.node, map_version)
        try:
            d = decide(planner_for, belief, start, goal, predict, max_looks=self.max_looks,
                       view_period_s=self.view_period_s, arrive_m=ARRIVED_M)
        except PredictUnavailable as e:  # no look on a guess: the belief route
            self.counters["predict_unavailable"] += 1
            b = planner_for(belief).plan(start, goal)
            return LookDecision("fallback", b if b.ok else None, f"the view prediction is unavailable ({e})"), None
        if d.kind != "look_then_pass":
            return d, None
        self.counters["looks"] += 1
        return d, Look(goal_id, d, self.hold_s)

    @staticmethod
    def passage_h(planner: Planner, look: Look) -> float:
        """The least exact belief h_s over the passage samples on the planner's map."""
        return float(np.min(planner.barrier.h_many(look.decision.passage)))

    def after_look(self, look: Look, planner: Planner, start: np.ndarray, goal: np.ndarray, asked: bool,
                   now: float | None = None) -> tuple[Plan, dict[str, object]] | None:
        """The look re-checked on the planner's current map: (the ordinary plan, its decision fields)
        when the look is over, else None (hold on, or keep flying to the viewpoint). Over: the
        ordinary plan goes through the passage (within PASSAGE_NEAR_M of a passage sample: it
        opened), or the robot held `hold_s`, or it is `asked` again while it holds (the
        controller's own hold timed out): then the ordinary plan is the long way, "fallback"."""
        now = time.monotonic() if now is None else now
        # (asked: the controller held and gave up; its position may lag this one's by a little)
        at_view = float(np.linalg.norm(np.asarray(start, dtype=np.float64) - look.viewpoint)) <= \
            ARRIVED_M * (2.0 if asked else 1.0)
        if at_view and look.t_arrived is None:
            look.t_arrived = now
        h, free = self.passage_h(planner, look), planner.h_free
        held = 0.0 if look.t_arrived is None else now - look.t_arrived
        if look.t_arrived is None and h < free:
            return None  # on the way, the passage still closed: fly on to the viewpoint (no search)
        plan = planner.plan(start, goal)
        if plan.ok and through(plan, look.decision.passage):
            self.counters["look_passes"] += 1
            where = f"after {held:.1f} s at the viewpoint" if look.t_arrived is not None else "on the way"
            return plan, decision_fields("look_then_pass", f"the passage opened {where} (h_s {h:.3f} m, free "
                                         f"from {free:.3f} m): through it", look.viewpoint, None)
        if look.t_arrived is not None and (held >= look.hold_s or asked):
            self.counters["look_fallbacks"] += 1
            why = f"held {held:.1f} s" + (" (the controller asked again)" if asked and held < look.hold_s else "")
            return plan, decision_fields("fallback", f"the passage did not open after looking ({why}; h_s {h:.3f} m, "
                                         f"free from {free:.3f} m): the long way", look.viewpoint, None)
        return None

    def due(self, look: Look, position: np.ndarray | None, map_version: int, now: float | None = None) -> bool:
        """Whether the look should be re-checked now: a map version not checked yet, the robot just
        at the viewpoint, or its hold over."""
        now = time.monotonic() if now is None else now
        if map_version != look.checked_version:
            return True
        if position is None:
            return False
        if look.t_arrived is None:
            return float(np.linalg.norm(position - look.viewpoint)) <= ARRIVED_M
        return now - look.t_arrived >= look.hold_s


def snapshot_planners(planner: Planner, index: SpatialIndex) -> PlannerFor:
    """The decision's planners on a snapshot (the service's planner and its index at one map
    version), all its own: the decision runs off the plan lock while the grid worker swaps versions
    in. The belief's own planner shares the snapshot's grid when that is a plain RiskGrid (read
    only: a plan copies its free set, an update makes a new grid), but not a LazyRiskField (its
    update takes its storage over): then it evaluates a field of its own. Other beliefs (the
    predicted ones) get planners on index.updated (the same structure)."""
    prm = planner.params

    def planner_for(m: SplatMap) -> Planner:
        ix = index.updated(m)
        barrier = SafetyBarrier.from_index(ix, prm.eps, prm.beta, prm.r_v, prm.barrier_tol)
        p = Planner(m, prm, barrier, height=planner.height, grid_source=ix, options=planner.opt)
        g = planner.grid
        if m is planner.map and g is not None and not isinstance(g, LazyRiskField):
            p.set_grid(g, planner.penalty)
        return p
    return planner_for


def through(plan: Plan, passage: np.ndarray) -> bool:
    """Whether the route passes the passage (within PASSAGE_NEAR_M of one of its samples [K, 3])."""
    d = np.linalg.norm(plan.points[:, None, :] - passage[None, :, :], axis=2)  # [P, K]: a route, a few samples
    return bool(len(passage)) and float(d.min()) <= PASSAGE_NEAR_M


def check_hold_s(hold_s: float) -> None:
    if not (math.isfinite(hold_s) and 0.0 < hold_s <= 60.0):
        raise ValueError(f"look_hold_s: expected a number in (0, 60] s, got {hold_s!r}")
