"""Routes that looking can open (issue 32 item 3): direct, look-then-pass, or the long way.

The planner plans on the belief: a splat's position variance sigma_i^2 (pos_var) widens its
risk, so a passage between uncertain splats can be closed on the belief and open on the
geometry. Looking shrinks sigma_i^2 by the Fisher information of the view (shared.perception
belief: 1/sigma_new^2 = 1/sigma^2 + mean_a F_a / sigma_y^2, which depends on the view and the
means, not on what is seen), so the belief after a view can be PREDICTED before flying there.

    decision = decide(planner_for, belief, start, goal, predict)

1. The belief route B (the long way, or none) and the geometric route G (pos_var 0: the
   route looking could at best open). G not shorter than B by `min_gain`: "direct" (B).
2. The passage: G's samples whose exact belief h_s is below the planner's check level.
3. Viewpoints: samples of G before the passage, `view_back` metres of arc back, free on the
   belief, facing the passage. For each, `predict(belief, position, yaw, n)` gives pos_var after
   n views from there (independent frames: their Fisher adds, so one render per pose serves
   every n: shared.perception.belief.ViewPredictor).
   The passage is expected to open when the predicted belief's h_s reaches the planner's free
   level at every passage sample (so its search can route there).
   Looking on the approach: from `approach_m` before the viewpoint the camera is aimed at the
   passage (the decision's yaw: a double integrator's camera yaw is free of its motion), a view
   every `view_period_s`; at cruise at most the approach takes approach_m / v_max, so at least
   n_app = floor(approach_m / (v_max T)) views. They are predicted in up to 4 stretches of the
   approach, each stretch's views from its first pose (the farthest from the passage: fewer pixels
   per splat, the least informative of the stretch), so the prediction errs towards "not on the
   way"; Fisher adds over poses. Opened on the approach: the route through is taken there, no
   stop: the look costs the routes only. Else the robot stops at the viewpoint and holds n views
   (the fewest that open it from there on top of the approach's, <= `max_looks`): the routes
   plus stop_and_go_s (the tracker's arrival and the re-acceleration, below) plus n T, in metres
   at cruise. Of the viewpoints that open it, the cheapest.
4. look_then_pass when that cost is at most `min_gain` times B's length (or B does not exist);
   else "fallback" (B), with the reason.

After the look the caller replans on the belief as it has become (an ordinary plan): if the
passage opened, that route goes through it; if not, it goes the long way. Nothing here is a
safety claim: every route is a plan of the ordinary planner (exactly checked on its own map),
and the filter is the last line, so a passage that did not open is never entered.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from shared.maps.splatmap import SplatMap
from shared.planning.path import Plan, Planner

APPROACH_M = 1.5  # the camera looks at the passage from this far before the viewpoint [m] (decide)
PlanKind = Literal["direct", "look_then_pass", "fallback"]
PLAN_KINDS: tuple[str, ...] = ("direct", "look_then_pass", "fallback")
PlannerFor = Callable[[SplatMap], Planner]  # a map (a belief) -> a planner on it
# (belief, position [3], yaw, n) -> pos_var [N] after n views from there (e.g. shared.perception.belief.ViewPredictor)
Predict = Callable[[SplatMap, np.ndarray, float, int], np.ndarray]


@dataclass(frozen=True)
class LookDecision:
    kind: PlanKind
    route: Plan | None  # what to fly now: B (direct, fallback) or start -> viewpoint (look_then_pass)
    reason: str  # why, in words (telemetry)
    through: Plan | None = None  # look_then_pass: viewpoint -> goal on the predicted belief
    viewpoint: np.ndarray | None = None  # [3]
    yaw: float = math.nan  # the heading to look in at the viewpoint [rad]
    n_looks: int = 0  # views to take there (independent frames: their Fisher adds)
    on_approach: bool = False  # predicted to open from the views on the approach (no stop at the viewpoint)
    passage: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # [K, 3] G's samples the belief blocks
    lengths: dict[str, float] = field(default_factory=dict)  # belief, geometric, look (view + through) [m]

    def summary(self) -> dict[str, object]:
        """The decision as plain numbers (telemetry, recordings)."""
        return {"plan_kind": self.kind, "reason": self.reason,
                "viewpoint": None if self.viewpoint is None else [float(v) for v in self.viewpoint],
                "yaw": None if math.isnan(self.yaw) else float(self.yaw), "n_looks": self.n_looks,
                "on_approach": self.on_approach,
                "passage_samples": int(len(self.passage)),
                **{f"length_{k}": float(v) if math.isfinite(v) else None for k, v in self.lengths.items()}}


def _length(plan: Plan | None) -> float:
    return plan.length if plan is not None and plan.ok else math.inf


def stop_and_go_s(v: float, kp: float, a_max: float, arrive_m: float) -> float:
    """The time [s] a stop at a viewpoint adds to flying past it at cruise v, for the path tracker
    (shared.planning.tracker): it arrives at v = min(v_max, kp d) (exponential, time constant 1/kp)
    from d0 = v/kp down to `arrive_m` (ln(d0 / arrive_m) / kp against (d0 - arrive_m) / v at
    cruise), and re-accelerates at a_max (v / (2 a_max) more than at cruise)."""
    d0 = v / kp
    if d0 <= arrive_m:
        return v / (2.0 * a_max)
    return math.log(d0 / arrive_m) / kp - (d0 - arrive_m) / v + v / (2.0 * a_max)


def approach_poses(to_view: Plan, approach_m: float, view_m: float, k_max: int = 4) -> list[tuple[np.ndarray, int]]:
    """The approach's views as (pose [3], views) for up to k_max stretches of the last `approach_m`
    of arc before the viewpoint (or all of the route): each stretch's views (one every `view_m` of
    arc: at cruise, the fewest) at its start, the pose of the stretch farthest from the passage."""
    s_end = float(to_view.s[-1])
    length = min(approach_m, s_end)
    n_all = int(length / view_m)
    if n_all == 0:
        return []
    k = min(k_max, n_all)
    out = []
    for i in range(k):
        j = min(int(np.searchsorted(to_view.s, s_end - length * (1.0 - i / k))), len(to_view.points) - 1)
        out.append((to_view.points[j].copy(), n_all * (i + 1) // k - n_all * i // k))
    return out


def opens(planner: Planner, passage: np.ndarray) -> bool:
    """Whether the planner's map frees every passage sample (h_s >= its free level)."""
    return float(np.min(planner.barrier.h_many(passage))) >= planner.h_free


def predict_looks(belief: SplatMap, predict: Predict, view: np.ndarray, yaw: float, passage: np.ndarray,
                  planner_for: PlannerFor, max_looks: int) -> tuple[int, SplatMap, Planner]:
    """The fewest views (<= max_looks) from `view` after which the predicted belief frees every
    passage sample (h_s >= the planner's free level, so its search can route there): (n, that
    belief, a planner on it); n = 0 when none does."""
    for n in range(1, max_looks + 1):
        m = belief.with_pos_var(np.asarray(predict(belief, view, yaw, n), dtype=np.float32))
        planner = planner_for(m)
        if opens(planner, passage):
            return n, m, planner
    return 0, m, planner


def decide(planner_for: PlannerFor, belief: SplatMap, start: np.ndarray, goal: np.ndarray, predict: Predict,
           min_gain: float = 0.8, view_back: tuple[float, ...] = (0.6, 1.0, 1.5, 2.0, 2.5),
           max_looks: int = 10, view_period_s: float = 0.05, approach_m: float = APPROACH_M,
           arrive_m: float = 0.15) -> LookDecision:
    """Direct, look-then-pass or fallback from `start` to `goal` on the `belief` (module docstring).
    `view_back`: arc lengths [m] before the passage at which viewpoints are tried; `max_looks`: the
    most views taken at a viewpoint (the robot holds there, one view every `view_period_s`);
    `approach_m`: the camera looks at the passage from this far [m] of the route before the
    viewpoint; `arrive_m`: the robot is at the viewpoint within this [m] (the stop's cost). Of the
    viewpoints that open the passage, the cheapest: route length plus, when the approach's views
    are not predicted to open it, the stop and the hold in metres of cruise."""
    on_belief = planner_for(belief)
    b = on_belief.plan(start, goal)
    g = planner_for(belief.with_pos_var(None)).plan(start, goal)
    lengths = {"belief": _length(b), "geometric": _length(g)}
    if not g.ok:
        return LookDecision("fallback", b if b.ok else None, f"no route even without uncertainty ({g.reason})",
                            lengths=lengths)
    if lengths["geometric"] > min_gain * lengths["belief"]:
        return LookDecision("direct", b, "looking could shorten the route by less than "
                            f"{100 * (1 - min_gain):.0f}%", lengths=lengths)
    h_g = np.asarray(on_belief.barrier.h_many(g.points), dtype=np.float64)
    blocked = np.flatnonzero(h_g < on_belief.h_check)
    if blocked.size == 0:  # G is free on the belief too: B differs only by its search
        return LookDecision("direct", b, "the geometric route is free on the belief", lengths=lengths)
    passage = g.points[blocked]
    first = int(blocked[0])
    aim = passage.mean(axis=0)
    tried, opening = 0, []  # (cost [m], viewpoint, yaw, views, to_view, through)
    prm = on_belief.params
    hold_m = view_period_s * prm.v_max  # a view held at the viewpoint, in metres of cruise
    stop_m = stop_and_go_s(prm.v_max, prm.kp, prm.a_max, arrive_m) * prm.v_max
    for back in view_back:
        j = int(np.searchsorted(g.s, g.s[first] - back))
        if j >= first or g.s[first] - back < 0.0 or h_g[j] < on_belief.h_free:
            continue
        view = g.points[j].copy()
        d = aim - view
        yaw = math.atan2(float(d[1]), float(d[0]))
        tried += 1
        to_view = on_belief.plan(start, view)
        if not to_view.ok:
            continue
        on_way = belief  # the belief after the approach's views (predicted)
        for pose, n in approach_poses(to_view, approach_m, hold_m):
            on_way = on_way.with_pos_var(np.asarray(predict(on_way, pose, yaw, n), dtype=np.float32))
        on_after = planner_for(on_way) if on_way is not belief else on_belief
        on_approach = on_way is not belief and opens(on_after, passage)
        n_looks, extra = max_looks, 0.0  # opened on the way: the hold only bounds a wrong prediction
        if not on_approach:  # the stop, and the fewest views at the viewpoint on top of the approach's
            n_looks, _, on_after = predict_looks(on_way, predict, view, yaw, passage, planner_for, max_looks)
            if n_looks == 0:
                continue  # views from here would not open it
            extra = stop_m + n_looks * hold_m
        through = on_after.plan(view, goal)
        look = _length(to_view) + _length(through)
        if math.isfinite(look):
            opening.append((look + extra, view, yaw, n_looks, on_approach, to_view, through))
    if not opening:
        why = "no viewpoint free on the belief before the passage" if tried == 0 else \
            f"none of {tried} reachable viewpoints would open the passage in {max_looks} views"
        return LookDecision("fallback", b if b.ok else None, why, passage=passage, lengths=lengths)
    cost, view, yaw, n_looks, on_approach, to_view, through = min(opening, key=lambda o: o[0])  # the cheapest look
    lengths["look"] = cost
    if cost > min_gain * lengths["belief"]:
        return LookDecision("fallback", b, f"the passage would open from {np.round(view, 2).tolist()}, but going "
                            f"there, looking and through ({cost:.1f} m) saves too little on the long way "
                            f"({lengths['belief']:.1f} m)", passage=passage, lengths=lengths)
    where = f"on the approach to {np.round(view, 2).tolist()}" if on_approach else \
        f"after {n_looks} views from {np.round(view, 2).tolist()}"
    return LookDecision("look_then_pass", to_view, f"the passage is expected to open {where} ({cost:.1f} m with "
                        f"the views against {lengths['belief']:.1f} m)", through=through, viewpoint=view, yaw=yaw,
                        n_looks=n_looks, on_approach=on_approach, passage=passage, lengths=lengths)
