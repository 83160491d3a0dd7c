"""Case II / III (paper Sec. V): unicycle with safety + perception barriers on a learned map belief.

    python -m benchmarks.case23 [--quick] [--scenes narrow_gap stonehenge] [--backend fisher|proxy]

In process, on the library (no services). A unicycle at the scene's fly height (dt = 0.05 s,
v <= 0.5 m/s, |omega| <= 1.5 rad/s) drives from start to goal with shared.safety.nominal.unicycle_goto
as u_ref, filtered by shared.safety.filter.SafetyFilter (AV@R h_s hard, perception rows soft / hard /
off). The map belief (shared.perception.belief.MapBelief) starts uncertain (uniform pos_var v0); every
`obs_every` ticks the robot's camera view (64x48, 60 deg, 4 m range) is observed: its Fisher is
added to H, pos_var shrinks, and the safety barrier is rebuilt on a new SpatialIndex (Remark:
the barriers are adaptive). Every `dir_every` ticks the perception directions come from
shared.perception.eig.info_directions on the current belief (risk mask around the current position and
look-ahead points towards the goal; ground splats are left out of the mask: the ground is no
obstacle for a robot at a fixed height, and masked ground below the robot pulls d_pi backwards,
where the camera can see it), backend "fisher" (FisherPrior sharing the belief's H) or
"proxy".

Drone rows (drone_off, drone_soft: shared.safety.dynamics.Drone at the fly height, u_ref from
shared.safety.nominal.nominal_input: PD on the position, yaw towards the direction of travel; soft:
both rows, w = 10, relative-gradient tau, the angular row with its cone, docs/design/maths.md).
Every row also carries issue 15's fields: model, perception (off/soft/hard), backend, t_goal_s,
task_unc_reduction (docs/experiments/case23/README.md), eig_acquired, slack_active_frac, min_h_s.

Experiments: caseII_q2, caseII_q1 (w_pi = 0.01), caseII_q2_w100 (slack weight 100x, w_pi = 1): the spatial row only
(Case II: d_eta is set to the current heading, so the angular row reads 0 >= -k_eta and never
binds); caseIII_q2: spatial + angular rows; off: Params(perception="off"); hard: both rows with
no slack (Params(perception="hard")).

Scenes: narrow_gap (gap 0.6 m; v0 = 0.1^2 m^2 makes h_s < 0 in the gap at the start: the passage
is closed until the robot has looked at it) and a stonehenge stand-in (an antipodal start/goal
pair at radius 3 m through the ring; the map cropped to a 3 m corridor around the segment so the
Fisher stays cheap on a 2-core CPU; v0 = 0.05^2 m^2).

deep_slot (round 3, docs/experiments/case23/README.md): narrow_gap with 1.6 m thick walls, a 0.8 m slot whose
inner faces run along the way through; v0 = 0.15^2 m^2, start (-2.5, 0), goal (2.5, 0).

Outputs (under --out-dir, default docs/experiments/case23; benchmarks.results): series/<scene>_series.json,
latest.json {"machine","commit","rows":[...]} and latest.md (a named --stem: named/<STEM>.json/.md);
plots/<scene>_barriers.png (h_s, h_pi, h_eta, slacks vs time) and plots/<scene>_paths.png (top view, the
path green where h_pi > 0), not kept in git (python -m benchmarks.plots case23 redraws them from series/);
--quick writes quick/latest.json and *_quick series (narrow_gap, three experiments, proxy directions, < ~90 s).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import cast

import numpy as np
import torch
from scipy.spatial import cKDTree

from benchmarks.provenance import RUN_COMMIT, machine
from benchmarks.results import EXPERIMENTS as RESULTS
from benchmarks.results import archive_previous, stem_path
from shared.maps.scenes import KIND_GROUND, make_scene
from shared.maps.splatmap import SplatMap
from shared.params import Params
from shared.perception.belief import MapBelief
from shared.perception.eig import ProxyEIG, ViewModel, info_directions, risk_mask
from shared.perception.relevance import DecisiveSet, arrival_ticks, decisive_set, route_samples
from shared.planning.path import Plan, Planner, PlanOptions
from shared.planning.tracker import PathTracker
from shared.safety.barrier import SafetyBarrier
from shared.safety.contact import GroundTruthContact
from shared.safety.dynamics import Drone, Unicycle, nominal_input
from shared.safety.filter import SafetyFilter, StallRelease
from shared.safety.interfaces import RobotModel
from shared.safety.nominal import unicycle_goto
from shared.safety.perception_rows import Directions as RowDirections
from shared.safety.spatial_index import SpatialIndex

ROOT = Path(__file__).resolve().parent.parent
DT = 0.05
GOAL_TOL = 0.3
VIEW = ViewModel(far=4.0)


MASK_AHEAD_M = 3.0  # the perception mask covers the optimistic route this far ahead [m]


@dataclass(frozen=True)
class Experiment:
    name: str
    q: int = 2
    # slack weights: at w = 1 the spatial row holds the heading on an uncertain wall edge
    # and the robot never lets go of it (see docs/experiments/case23/README.md); 0.01 lets the goal win
    w_pi: float = 0.01
    w_eta: float = 0.01
    perception: str = "soft"
    angular: bool = False  # Case III: the angular row takes d_eta from the EIG
    model: str = "unicycle"  # "unicycle" | "drone" (camera yaw independent of motion)
    planned: bool = False  # follow shared.planning routes on the belief, replanned (docs/experiments/case23/README.md)
    backend: str | None = None  # the directions backend; None: Config.backend
    # look-ahead phase: approach the blocked short way while it may open (docs/experiments/case23/README.md)
    look: bool = False
    mask: str = "risk"  # "risk": eq. 8-10 along the route; "route": the non-ground splats within 1 m of it
    # issue 34: the perception rows are released while progress stalls (shared.safety.filter.StallRelease)
    release: bool = True
    beta1: float | None = None  # the mask's constants; None: Params' (beta1 0.9 m, beta2 0: a fixed radius)
    beta2: float | None = None
    mask_from: float = 0.0  # > 0: the mask's route points start this far ahead (Route.mask_points) [m]

    def __post_init__(self) -> None:
        if not 0.0 <= self.mask_from < MASK_AHEAD_M:
            raise ValueError(f"mask_from: expected a distance in [0, {MASK_AHEAD_M}) m, got {self.mask_from}")


EXPERIMENTS = {
    "caseII_q2": Experiment("caseII_q2"),
    "caseII_q1": Experiment("caseII_q1", q=1),
    "caseII_q2_w100": Experiment("caseII_q2_w100", w_pi=1.0),
    "caseIII_q2": Experiment("caseIII_q2", angular=True),
    "off": Experiment("off", perception="off"),
    "hard": Experiment("hard", perception="hard", angular=True),
    # the drone: the rows act on the yaw rate only, so a high slack weight cannot stall it
    # planned rows (issue 15, docs/experiments/case23/README.md "Scenes where looking matters"): the route from the
    # planner on the current belief, PathTracker as u_ref, replanned every REPLAN_EVERY ticks
    "uni_off": Experiment("uni_off", perception="off", planned=True),
    "uni_soft": Experiment("uni_soft", angular=True, planned=True),
    "uni_hard": Experiment("uni_hard", perception="hard", angular=True, planned=True),
    "drone_off": Experiment("drone_off", perception="off", model="drone", planned=True),
    "drone_soft": Experiment("drone_soft", w_pi=10.0, w_eta=10.0, angular=True, model="drone", planned=True),
    "drone_hard": Experiment("drone_hard", perception="hard", angular=True, model="drone", planned=True),
    "drone_soft_proxy": Experiment("drone_soft_proxy", w_pi=10.0, w_eta=10.0, angular=True, model="drone",
                                   planned=True, backend="proxy"),
    # the look-ahead phase (docs/experiments/case23/README.md, "Look-ahead phase"): while the short (mean-map) route is
    # blocked under the belief, follow it towards its blocked part and look; give up after a hold.
    # drone_off_look is the control row: the same route policy with perception off (camera along travel)
    "drone_soft_look": Experiment("drone_soft_look", w_pi=10.0, w_eta=10.0, angular=True, model="drone",
                                  planned=True, look=True),
    "drone_off_look": Experiment("drone_off_look", perception="off", model="drone", planned=True, look=True),
    "uni_soft_look": Experiment("uni_soft_look", angular=True, planned=True, look=True),
    "uni_off_look": Experiment("uni_off_look", perception="off", planned=True, look=True),
    # the perception target = the task-relevant set's definition (splats within 1 m of the route ahead)
    "drone_soft_look_route": Experiment("drone_soft_look_route", w_pi=10.0, w_eta=10.0, angular=True, model="drone",
                                        planned=True, look=True, mask="route"),
    # the unicycle at a 10x higher slack weight (0.1 deadlocked on narrow_gap without a planner, round 1)
    "uni_soft_w0.1": Experiment("uni_soft_w0.1", w_pi=0.1, w_eta=0.1, angular=True, planned=True),
    # issue 34: the unicycle's weight chosen on benchmarks.random_perception's TUNE_SEEDS (--tune-unicycle: the largest
    # median payoff with median time ratio <= 1.1; 0.3 cost 1.22x the time)
    "uni_soft_w0.2": Experiment("uni_soft_w0.2", w_pi=0.2, w_eta=0.2, angular=True, planned=True),
    "uni_soft_look_w0.1": Experiment("uni_soft_look_w0.1", w_pi=0.1, w_eta=0.1, angular=True, planned=True, look=True),
    # issue 34: the same rows without the stall release (round 4e's deadlock), and with the paper's mask form
    "uni_soft_w0.1_norelease": Experiment("uni_soft_w0.1_norelease", w_pi=0.1, w_eta=0.1, angular=True,
                                          planned=True, release=False),
    "drone_soft_paper_mask": Experiment("drone_soft_paper_mask", w_pi=10.0, w_eta=10.0, angular=True,
                                        model="drone", planned=True, beta1=1.0, beta2=1.0),
    "uni_soft_w0.1_paper_mask": Experiment("uni_soft_w0.1_paper_mask", w_pi=0.1, w_eta=0.1, angular=True,
                                           planned=True, beta1=1.0, beta2=1.0),
    # the slack weight range of the drone (w_pi = w_eta)
    "drone_soft_look_w0.1": Experiment("drone_soft_look_w0.1", w_pi=0.1, w_eta=0.1, angular=True, model="drone",
                                       planned=True, look=True),
    "drone_soft_look_w1": Experiment("drone_soft_look_w1", w_pi=1.0, w_eta=1.0, angular=True, model="drone",
                                     planned=True, look=True),
    "drone_soft_look_w100": Experiment("drone_soft_look_w100", w_pi=100.0, w_eta=100.0, angular=True, model="drone",
                                       planned=True, look=True),
}
PLANNED = ("uni_off", "uni_soft", "uni_hard", "drone_off", "drone_soft", "drone_hard", "drone_soft_proxy",
           "drone_soft_look", "drone_off_look", "uni_soft_look", "uni_off_look", "drone_soft_look_w0.1",
           "drone_soft_look_w1", "drone_soft_look_w100", "drone_soft_look_route", "uni_soft_w0.1",
           "uni_soft_look_w0.1", "uni_soft_w0.2", "uni_soft_w0.1_norelease", "drone_soft_paper_mask",
           "uni_soft_w0.1_paper_mask")
# the planner needs h_s >= h_margin + 0.05 m; the clearance preference is short so a 0.8 m gap is not
# dearer than the way round (docs/experiments/case23/README.md)
PLAN_OPTIONS = PlanOptions(clearance_free=0.05, clearance_check=0.03, clearance_pref=0.2)
REPLAN_EVERY = 20  # ticks (1 s)
SWITCH_GAIN_M = 0.3  # a new route replaces the current one when at least this much shorter [m]
# look-ahead phase (set before the look rows were run; LOOK_NEAR_M from a hover test that is not a
# reported row: views from 2.6 m barely open side_gap's gap, views from ~1.1 m open it in ~4 views)
LOOK_GAIN_M = 0.5  # the phase starts when the belief route is at least this much longer than the short one [m]
LOOK_NEAR_M = 1.0  # "at the blocked part": within this of the first blocked sample of the short route [m]
LOOK_HOLD_S = 3.0  # give up after this long at the blocked part without it opening [s]
LOOK_MAX_S = 12.0  # or after this long in the phase [s]


@dataclass(frozen=True)
class Setup:
    scene: str
    v0: float  # initial pos_var [m^2]
    start: tuple[float, float, float]  # x, y, heading
    goal: tuple[float, float]
    max_steps: int
    crop: float | None = None  # keep splats within this horizontal distance of the start-goal segment
    scene_kw: dict = field(default_factory=dict)
    builder: str | None = None  # the make_scene name when it differs from `scene`
    probe: tuple[float, float] = (0.0, 0.0)  # the gap (h_s probe; a path within 0.6 m of it took the short way)
    short_probe: tuple[float, float] | None = None  # where "took the short way" is read, when not the probe
    gap: bool = True  # a passage the prior closes; False: no short way to take (route "n/a")
    # the planner's grid pad (PlanOptions.pad); None: PLAN_OPTIONS'. A scene whose splats do not span its workspace
    # (benchmarks.random_perception's, without ground) sets it so that the grid covers start and goal
    plan_pad: float | None = None

    @property
    def plan_options(self) -> PlanOptions:
        return PLAN_OPTIONS if self.plan_pad is None else replace(PLAN_OPTIONS, pad=self.plan_pad)


SETUPS = {
    "narrow_gap": Setup("narrow_gap", 0.1 ** 2, (-2.0, 0.0, 0.0), (2.0, 0.0), 400, None, {"gap": 0.6}),
    "stonehenge": Setup("stonehenge", 0.05 ** 2, (-3.0, 0.4, 0.0), (3.0, 0.4), 500, 3.0),
    # closed under the prior, open on the mean map (docs/experiments/case23/README.md); the start heading of planned
    # rows is along the first route
    "narrow_gap_closed": Setup("narrow_gap_closed", 0.15 ** 2, (-2.0, 0.0, 0.0), (2.0, 0.0), 800, None,
                               {"gap": 0.8}, builder="narrow_gap"),
    "side_gap": Setup("side_gap", 0.15 ** 2, (-2.0, 0.0, 0.0), (2.0, 0.0), 800, None, {}, probe=(0.0, 1.6)),
    # round 3 (docs/experiments/case23/README.md): the slot's inner faces run along the way through
    # (seen edge-on along travel)
    "deep_slot": Setup("deep_slot", 0.15 ** 2, (-2.5, 0.0, 0.0), (2.5, 0.0), 900, None, {}),
    # round 4 (docs/experiments/case23/README.md): a door beside the way round; its near jamb is never in a forward view
    "side_door": Setup("side_door", 0.15 ** 2, (-2.5, 0.0, 0.0), (0.0, 2.2), 1000, None, {}, probe=(0.0, 0.85),
                       short_probe=(0.0, 1.4)),
    # round 4b: the same map, the start 0.8 m past the door (the door behind the first leg)
    "side_door_behind": Setup("side_door_behind", 0.15 ** 2, (0.8, 0.0, 0.0), (0.0, 2.2), 1000, None, {},
                              builder="side_door", probe=(0.0, 0.85), short_probe=(0.0, 1.4)),
    # round 4c: the real donut (no ground, no closed gap): the route round it, a prior fitting a trained map
    "donut_pass": Setup("donut_pass", 0.05 ** 2, (-2.8, 0.0, 0.0), (2.8, 0.0), 900, None, {}, builder="donut",
                        gap=False),
    # round 4f: the 100K trained-like stand-in with the planner (issue 15, step 2)
    "trained_100k": Setup("trained_100k", 0.05 ** 2, (0.0, -2.4, 0.0), (0.0, 2.4), 1000, None, {}, gap=False),
}


@dataclass
class Config:
    scenes: tuple[str, ...] = ("narrow_gap", "stonehenge")
    experiments: tuple[str, ...] = tuple(EXPERIMENTS)
    backend: str = "fisher"
    obs_every: int = 10  # ticks between observations (2 Hz)
    dir_every: int = 10  # ticks between EIG direction updates (2 Hz)
    max_steps: int | None = None  # override the setup's
    out_dir: str = str(RESULTS / "case23")
    stem: str = "case23"
    plots: bool = True
    fig_suffix: str | None = None  # appended to the figure names; None: from the stem
    merge: list[str] | None = None  # only merge these result stems (no runs)


def load_setup(s: Setup) -> tuple[SplatMap, float, np.ndarray]:
    """(map, fly height, maskable [N] bool: the splats the perception mask may select)."""
    sc = make_scene(s.builder or s.scene, **s.scene_kw)
    m = sc.map
    maskable = np.ones(len(m), dtype=bool) if sc.kinds is None else sc.kinds != KIND_GROUND
    if s.crop is not None:
        a, b = np.array(s.start[:2]), np.array(s.goal)
        xy = m.means[:, :2].astype(np.float64)
        t = np.clip(((xy - a) @ (b - a)) / ((b - a) @ (b - a)), 0, 1)
        d = np.linalg.norm(xy - (a + t[:, None] * (b - a)), axis=1)
        m, maskable = m.subset(d <= s.crop), maskable[d <= s.crop]
    return m, sc.fly_height, maskable


def _barrier(m: SplatMap, p: Params) -> SafetyBarrier:
    return SafetyBarrier.from_index(SpatialIndex(m), p.eps, p.beta, p.r_v, p.barrier_tol)


class Route:
    """The planned rows' route: the planner on the current belief (replanned), the tracker that
    follows it, and the optimistic route on the mean map (pos_var ignored) that the perception
    mask covers; `decisive`: splats within 0.5 m of the optimistic route from the start where the
    prior blocks it (h_s < the planner's h_free)."""

    def __init__(self, belief: MapBelief, params: Params, filt: SafetyFilter, height: float,
                 goal: np.ndarray, look: bool = False, options: PlanOptions = PLAN_OPTIONS) -> None:
        self.belief, self.params, self.filt, self.height, self.goal = belief, params, filt, height, goal
        self.options = options
        # look-ahead phase state: None (not started), "look", "done" (opened or given up)
        self.look = look
        self.phase: str | None = None
        self.look_t0 = self.near_t0 = None
        self.look_s = 0.0
        self.gave_up = False
        self.opened_t: float | None = None
        mean = belief.base
        self.optimist = Planner(mean, params, _barrier(mean, params), height=height, options=options)
        self.tracker: PathTracker | None = None
        self.opt_route: Plan | None = None
        self.followed: list[Plan] = []
        self.switch_t: list[float] = []
        self.replans = self.switches = 0
        self.first_length: float | None = None
        self.t_plan = 0.0
        self.decisive = np.zeros(len(mean), dtype=bool)
        self._t = 0.0

    def replan(self, p: np.ndarray, force: bool = False) -> None:
        t0 = time.perf_counter()
        first = self.opt_route is None
        opt = self.optimist.plan(p, self.goal)
        self.opt_route = opt if opt.ok else self.opt_route
        planner = Planner(self.belief.map, self.params, self.filt.barrier, height=self.height, options=self.options)
        new = planner.plan(p, self.goal)
        self.replans += 1
        if first and self.opt_route is not None:
            hp = self.filt.barrier  # the prior's barrier (the first replan runs before any view)
            pts = self.opt_route.points
            blocked = pts[np.array([hp.h(q) < planner.h_free for q in pts])]
            tree = cKDTree(self.belief.base.means.astype(np.float64))
            for ids in tree.query_ball_point(blocked, 0.5) if len(blocked) else []:
                self.decisive[ids] = True
        cur = self.tracker
        take = False
        if self.look and self.phase != "done" and self._look_step(p, new, planner.h_free):
            self.t_plan += time.perf_counter() - t0
            self._t += REPLAN_EVERY * DT
            return
        if new.ok:
            if cur is None:
                take = True
            else:
                i = cur.index
                remaining = cur.plan.length - float(cur.plan.s[i])
                rest = cur.plan.points[i::4]
                clear = all(self.filt.barrier.h(q) >= planner.h_check for q in rest[1:])
                take = force or new.length < remaining - SWITCH_GAIN_M or not clear
        if take:
            self.tracker = PathTracker(new, self.params)
            self.followed.append(new)
            self.switch_t.append(self._t)
            self.switches += cur is not None
            if self.first_length is None:
                self.first_length = new.length
        self.t_plan += time.perf_counter() - t0
        self._t += REPLAN_EVERY * DT

    def _look_step(self, p: np.ndarray, new: Plan, h_free: float) -> bool:
        """The look-ahead phase: True when it chose the route to follow (the optimistic one)."""
        opt = self.opt_route
        if opt is None or not opt.ok:
            self.phase = "done"
            return False
        blocked_by_belief = not new.ok or new.length > opt.length + LOOK_GAIN_M
        if not blocked_by_belief:  # the short way is open under the belief (or never was blocked)
            if self.phase == "look":
                self.opened_t = self._t
            self.phase = "done"
            return False
        h = self.filt.barrier
        pts = opt.points
        blocked = np.array([h.h(q) < h_free for q in pts[::2]])
        d_block = float(np.linalg.norm(pts[::2][int(np.argmax(blocked))] - p)) if blocked.any() else 0.0
        if self.phase is None:
            self.phase, self.look_t0 = "look", self._t
        near = d_block <= LOOK_NEAR_M
        self.near_t0 = (self.near_t0 if self.near_t0 is not None else self._t) if near else None
        if ((self.near_t0 is not None and self._t - self.near_t0 >= LOOK_HOLD_S)
                or self._t - cast(float, self.look_t0) >= LOOK_MAX_S):
            self.phase, self.gave_up = "done", True
            self.look_s = self._t - cast(float, self.look_t0)
            return False
        self.look_s = self._t - cast(float, self.look_t0)
        self.tracker = PathTracker(opt, self.params)  # towards the blocked part (the filter keeps h_s >= 0)
        if not self.followed or self.followed[-1] is not opt:
            self.followed.append(opt)
            self.switch_t.append(self._t)
        if self.first_length is None:
            self.first_length = opt.length
        return True

    def heading_at_start(self, p: np.ndarray, default: float) -> float:
        if self.tracker is None:
            return default
        pts = self.tracker.plan.points
        d = pts[min(10, len(pts) - 1)] - p
        return float(np.arctan2(d[1], d[0])) if np.hypot(d[0], d[1]) > 1e-6 else default

    def mask_points(self, p: np.ndarray, start: float = 0.0) -> np.ndarray:
        """The current position and points every 0.5 m up to MASK_AHEAD_M along the optimistic route;
        `start` > 0: the points from `start` ahead only (what the route has reached is left out)."""
        r = self.opt_route
        if r is None:
            return p[None].copy()
        i = int(np.argmin(np.linalg.norm(r.points - p, axis=1)))
        s = r.s[i] + np.arange(max(0.5, start), MASK_AHEAD_M + 1e-9, 0.5)
        j = np.minimum(np.searchsorted(r.s, s), len(r.points) - 1)
        return r.points[j] if start > 0 else np.concatenate([p[None], r.points[j]])


DEADLOCK_WINDOW_S = 5.0  # not reached, and moved less than DEADLOCK_MOVE_M over the last 5 s: a deadlock
DEADLOCK_MOVE_M = 0.25


def decisive_for(setup: Setup, gt: SplatMap, height: float) -> DecisiveSet:
    """Issue 34's common set (shared.perception.relevance): the splats that decide h_s within the stopping
    envelope along the route planned from the start on the prior belief (every row of a setup plans the
    same one; a failed plan: the straight segment at v_max)."""
    params = Params()
    belief = MapBelief(gt, setup.v0, view=VIEW)
    start = np.array([setup.start[0], setup.start[1], height])
    goal = np.array([setup.goal[0], setup.goal[1], height])
    plan = Planner(belief.map, params, _barrier(belief.map, params), height=height,
                   options=setup.plan_options).plan(start, goal)
    pts, v = (plan.points, plan.speed) if plan.ok else (np.stack([start, goal]), np.full(2, params.v_max))
    route, speed = route_samples(pts, v)
    m = belief.map
    return decisive_set(m.means, m.covariances, np.asarray(m.pos_var, dtype=np.float64), route, speed,
                        eps=params.eps, beta=params.beta, r_v=params.r_v, a_max=params.a_max)


def own_path_payoff(m: SplatMap, pv_prior: np.ndarray, path: np.ndarray, speed: np.ndarray, view_ticks: np.ndarray,
                    view_log: list[tuple[np.ndarray, np.ndarray]], params: Params) -> tuple[DecisiveSet, float]:
    """The payoff ahead on the row's own executed path (its decisive set on the prior belief, at the speeds it
    flew), beside the common set's: a row that found a shorter way is not scored on splats it never needed.
    `view_log`: per view, (the splats it changed, their pos_var after it)."""
    route, v = route_samples(path, speed)
    own = decisive_set(m.means, m.covariances, pv_prior, route, v, eps=params.eps, beta=params.beta, r_v=params.r_v,
                       a_max=params.a_max)
    cur = pv_prior[own.ids].copy()
    views = np.empty((len(view_log), len(own.ids)))
    for n, (ids, vals) in enumerate(view_log):
        j = np.searchsorted(own.ids, ids)
        hit = (j < len(own.ids)) & (own.ids[np.minimum(j, len(own.ids) - 1)] == ids) if len(own.ids) else ids < 0
        cur[j[hit]] = vals[hit]
        views[n] = cur
    return own, own.payoff_ahead(view_ticks, views, arrival_ticks(path, own.points, own.envelope))


def run(
    setup: Setup, exp: Experiment, cfg: Config, gt: SplatMap, height: float, maskable: np.ndarray,
    decisive: DecisiveSet | None = None,
) -> tuple[dict, dict]:
    params = Params(q=exp.q, w_pi=exp.w_pi, w_eta=exp.w_eta, perception=exp.perception)
    if exp.beta1 is not None or exp.beta2 is not None:
        params = params.updated(beta1=exp.beta1 if exp.beta1 is not None else params.beta1,
                                beta2=exp.beta2 if exp.beta2 is not None else params.beta2)
    decisive = decisive if decisive is not None else decisive_for(setup, gt, height)
    release = StallRelease() if exp.release else None
    released_ticks = 0
    drone = exp.model == "drone"
    model: RobotModel = Drone() if drone else Unicycle(height=height)
    belief = MapBelief(gt, setup.v0, view=VIEW)
    tree = cKDTree(belief.base.means.astype(np.float64))
    filt = SafetyFilter(model, _barrier(belief.map, params), params)
    contact = GroundTruthContact(gt, params.r_v)
    start = np.array([setup.start[0], setup.start[1], height])
    goal = np.array([setup.goal[0], setup.goal[1], height])
    heading0 = setup.start[2]
    route = (Route(belief, params, filt, height, goal, look=exp.look, options=setup.plan_options) if exp.planned
             else None)
    if route is not None:
        route.replan(start)
        heading0 = route.heading_at_start(start, heading0)
    x = model.state_from(start, heading0)
    yaw_of = (lambda xx: float(xx[6])) if drone else (lambda xx: float(xx[2]))  # noqa: E731
    gap_probe = np.array([setup.probe[0], setup.probe[1], height])
    h_probe0 = filt.barrier.h(gap_probe)
    steps = cfg.max_steps or setup.max_steps
    series = {k: [] for k in ("t", "x", "y", "theta", "h_s", "h_pi", "h_eta", "delta_pi", "delta_eta", "status",
                              "v", "omega")}
    obs_t, obs_eig, obs_var = [], [], []
    view_ticks: list[int] = []
    view_pv: list[np.ndarray] = []  # the decisive splats' pos_var after each view (the payoff ahead)
    pv_prior = np.asarray(belief.map.pos_var, dtype=np.float64).copy()
    view_log: list[tuple[np.ndarray, np.ndarray]] = []  # per view: the splats it changed and their pos_var
    pv_last = pv_prior.copy()
    dirs = None
    n_infeasible = collisions = 0
    in_contact = False
    reached_t = None
    t_dirs = t_obs = 0.0
    for k in range(steps):
        p = model.position(x)
        if k % cfg.obs_every == 0:
            t0 = time.perf_counter()
            o = belief.observe_pose(p, yaw_of(x))
            filt.barrier = _barrier(belief.map, params)
            t_obs += time.perf_counter() - t0
            obs_t.append(k * DT)  # every view, t = 0 included (issue 34 item 5)
            view_ticks.append(k)
            pv_now = np.asarray(belief.map.pos_var, dtype=np.float64)
            view_pv.append(pv_now[decisive.ids])
            changed = np.flatnonzero(pv_now != pv_last)
            view_log.append((changed, pv_now[changed]))
            pv_last = pv_now.copy()
            obs_eig.append(o.eig)
            obs_var.append(o.mean_var_after)
        if route is not None and k > 0 and k % REPLAN_EVERY == 0:
            route.replan(p)
        if params.perception != "off" and k % cfg.dir_every == 0:
            t0 = time.perf_counter()
            ahead = goal - p
            dist = float(np.linalg.norm(ahead))
            u_dir = ahead / dist if dist > 1e-9 else model.heading(x)
            wp = (route.mask_points(p, exp.mask_from) if route is not None
                  else np.array([p + u_dir * min(s, dist) for s in (0.0, 0.5, 1.0, 1.5)]))
            if exp.mask == "route":  # every 0.1 m between the mask points, splats within 1 m
                dense = np.concatenate([np.linspace(a, b, 6) for a, b in zip(wp[:-1], wp[1:])]) if len(wp) > 1 else wp
                mask = np.zeros(len(gt), dtype=bool)
                for ids in tree.query_ball_point(dense, 1.0):
                    mask[ids] = True
                mask &= maskable
            else:
                r_min = filt.barrier.risk_min(wp)
                mask = risk_mask(belief.base.means, wp, r_min, params.beta1, params.beta2, tree=tree) & maskable
            field_ = belief.fisher_prior if (exp.backend or cfg.backend) == "fisher" else ProxyEIG.from_map(belief.map)
            dirs = info_directions(field_, p, yaw_of(x), mask)
            t_dirs += time.perf_counter() - t0
        row_dirs = None
        # a unicycle's off rows too: the tracker jams them at a wall as well (procedural seed 5), and a stall
        # replans and rejoins the route; a drone's off rows and the look rows keep none (the look phase holds
        # still on purpose)
        rows_on = (release is None or (params.perception == "off" and (drone or exp.look))
                   or release.use_rows(k * DT, p))
        released_ticks += not rows_on
        if release is not None and release.just_released and route is not None:
            route.replan(p, force=True)  # the jam outlives the rows under the old route's tracker
        if dirs is not None and params.perception != "off" and rows_on:
            d_eta = dirs.d_eta if exp.angular else model.heading(x)
            row_dirs = RowDirections(d_pi=dirs.d_pi, d_eta=d_eta, grad_norm=dirs.grad_norm, eig=dirs.eig)
        if route is not None and route.tracker is not None:
            u_ref = route.tracker.step(model, x, rejoin=not rows_on).u_ref  # released: back to the route first
        else:
            u_ref = nominal_input(model, x, goal, params) if drone else unicycle_goto(x, goal, params)
        res = filt.step(x, u_ref, row_dirs)
        qp = res.info["qp"]
        n_infeasible += res.status != "ok"
        for key, val in (("t", k * DT), ("x", x[0]), ("y", x[1]), ("theta", yaw_of(x)), ("h_s", res.h),
                         ("h_pi", res.info["h_pi"]), ("h_eta", res.info["h_eta"] if exp.angular else None),
                         ("delta_pi", qp.delta_pi if row_dirs is not None else None),
                         ("delta_eta", qp.delta_eta if (row_dirs is not None and exp.angular) else None),
                         ("status", res.status),
                         ("v", float(np.linalg.norm(x[3:6])) if drone else float(res.u[0])),
                         ("omega", float(res.u[-1]))):
            series[key].append(None if val is None else (val if isinstance(val, str) else float(val)))
        x = model.step(x, res.u, DT)
        c, _ = contact.clearance(model.position(x))
        if c < 0 and not in_contact:
            collisions += 1
        in_contact = c < 0
        if np.hypot(x[0] - goal[0], x[1] - goal[1]) <= GOAL_TOL and (not drone or np.linalg.norm(x[3:6]) < 0.1):
            reached_t = (k + 1) * DT
            break
    tail = np.c_[series["x"], series["y"]][-int(DEADLOCK_WINDOW_S / DT):]
    deadlock = reached_t is None and float(np.max(np.linalg.norm(tail - tail[-1], axis=1))) < DEADLOCK_MOVE_M
    # uncertainty reduction of the splats within 1 m of the executed path
    path = np.c_[series["x"], series["y"], np.full(len(series["x"]), height)]
    near = np.zeros(len(gt), dtype=bool)
    for ids in tree.query_ball_point(path[::5], 1.0):
        near[ids] = True
    pv = belief.map.pos_var.astype(np.float64)
    red = float(1.0 - pv[near].mean() / setup.v0) if near.any() else 0.0
    extra: dict = {}
    if route is not None:
        # issue 15's task-relevant set: near the executed path, or decisive for passability
        dec = route.decisive
        task = near | dec
        sx, sy = setup.short_probe or setup.probe
        short = bool(np.min(np.hypot(path[:, 0] - sx, path[:, 1] - sy)) <= 0.6)
        extra = {"path_unc_reduction": red,
                 "decisive_unc_reduction": float(1.0 - pv[dec].mean() / setup.v0) if dec.any() else None,
                 "n_decisive": int(dec.sum()), "route": ("short" if short else "long") if setup.gap else "n/a",
                 "path_length_m": float(np.sum(np.hypot(np.diff(path[:, 0]), np.diff(path[:, 1])))),
                 "replans": route.replans, "route_switches": route.switches,
                 "first_route_m": route.first_length, "planning_s": round(route.t_plan, 2),
                 "look": exp.look, "look_s": round(route.look_s, 2) if exp.look else None,
                 "look_gave_up": route.gave_up if exp.look else None, "opened_t_s": route.opened_t}
        red = float(1.0 - pv[task].mean() / setup.v0) if task.any() else 0.0
        # a variant (added after the first look rows were seen, reported beside the defined metric, not
        # instead of it): the same sets without the ground splats, which are ~70% of the path set, lie
        # 0.6 m below the fly height and are outside the camera's view below ~1.45 m ahead at pitch 0
        ob = task & maskable
        extra["task_unc_reduction_obstacles"] = float(1.0 - pv[ob].mean() / setup.v0) if ob.any() else None
        extra["n_task"], extra["n_task_obstacles"] = int(task.sum()), int(ob.sum())
    h_probe1 = filt.barrier.h(gap_probe)
    row = {"experiment": exp.name, "scene": setup.scene, "q": exp.q, "w_pi": exp.w_pi,
           "perception": exp.perception if exp.perception != "soft" else ("soft+angular" if exp.angular else "soft"),
           "reached": reached_t is not None, "collisions": collisions,
           "min_h_s": float(np.min(series["h_s"])), "infeasible_qp": int(n_infeasible),
           "uncertainty_reduction": red, "eig_acquired": float(sum(obs_eig)),
           "time_to_goal_s": reached_t, "steps": len(series["t"]), "views": belief.n_views,
           "h_s_probe_initial": float(h_probe0), "h_s_probe_final": float(h_probe1),
           "backend": (exp.backend or cfg.backend) if exp.perception != "off" else None,
           "directions_s": round(t_dirs, 2), "observations_s": round(t_obs, 2)}
    # the fields of issue 15 (task_unc_reduction: docs/experiments/case23/README.md)
    slack = [max(a or 0.0, b or 0.0) for a, b in zip(series["delta_pi"], series["delta_eta"])]
    pv_final = belief.map.pos_var.astype(np.float64)
    arrival = arrival_ticks(path, decisive.points, decisive.envelope)
    payoff_ahead = decisive.payoff_ahead(np.array(view_ticks), np.array(view_pv).reshape(len(view_ticks), -1),
                                         arrival)
    own, own_payoff = own_path_payoff(belief.map, pv_prior, path, np.abs(np.array(series["v"], dtype=np.float64)),
                                      np.array(view_ticks), view_log, params)
    row.update(decisive_payoff=decisive.payoff(pv_final), decisive_payoff_ahead=payoff_ahead,
               decisive_payoff_own=own_payoff, n_decisive_own=int(len(own.ids)),
               n_decisive_ahead=int(len(decisive.ids)),
               decisive_weight_sum=float(decisive.weight.sum()), decisive_points=decisive.n_binding_points,
               deadlock=deadlock, released_s=round(released_ticks * DT, 2),
               releases=release.releases if release is not None else 0,
               n_views_eig=len(obs_eig), beta1=params.beta1, beta2=params.beta2)
    row.update(model=exp.model, perception=exp.perception, t_goal_s=reached_t, task_unc_reduction=red,
               slack_active_frac=float(np.mean([v > 1e-6 for v in slack])) if slack else 0.0,
               angular=exp.angular, planned=exp.planned, **extra)
    series.update(obs_t=obs_t, obs_eig=obs_eig, obs_mean_var=obs_var)
    if route is not None:
        series.update(routes=[[round(float(v), 3) for v in r.points[::4, :2].ravel()] for r in route.followed],
                      route_t=route.switch_t)
    return row, series


def table(rows: list[dict]) -> str:
    out = ("| scene | experiment | perception | q | w_pi | reached | t goal [s] | collisions | min h_s [m] | "
           "infeasible QP | unc. reduction | EIG acquired | h_s(gap/mid) start -> end [m] |\n"
           "|---|---|---|---|---|---|---|---|---|---|---|---|---|\n")
    for r in rows:
        tg = "-" if r["time_to_goal_s"] is None else f"{r['time_to_goal_s']:.2f}"
        perc = f"{r.get('model', 'unicycle')} {r['perception']}{'+angular' if r.get('angular') else ''}"
        out += (f"| {r['scene']} | {r['experiment']} | {perc} | {r['q']} | {r['w_pi']:g} | "
                f"{'yes' if r['reached'] else 'no'} | {tg} | {r['collisions']} | {r['min_h_s']:.4f} | "
                f"{r['infeasible_qp']} | {100 * r['uncertainty_reduction']:.1f}% | {r['eig_acquired']:.3g} | "
                f"{r['h_s_probe_initial']:.4f} -> {r['h_s_probe_final']:.4f} |\n")
    return out


def planned_table(rows: list[dict]) -> str:
    """The planned rows with issue 15's fields (task_unc_reduction: docs/experiments/case23/README.md)."""
    out = ("| scene | experiment | model | perception | backend | w_pi | look | reached | t goal [s] | route | "
           "path [m] | collisions | task unc. red. | task, no ground | decisive unc. red. | path unc. red. | "
           "EIG acquired | slack active | min h_s [m] | infeasible QP | h_s(gap) start -> end [m] |\n"
           "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n")
    pct = lambda v: "-" if v is None else f"{100 * v:.1f}%"  # noqa: E731
    for r in rows:
        if not r.get("planned"):
            continue
        tg = "-" if r["t_goal_s"] is None else f"{r['t_goal_s']:.2f}"
        look = "-" if not r.get("look") else ("gave up" if r.get("look_gave_up") else
                                              (f"opened {r['opened_t_s']:.0f} s" if r.get("opened_t_s") is not None
                                               else "yes"))
        out += (f"| {r['scene']} | {r['experiment']} | {r['model']} | {r['perception']} | {r['backend'] or '-'} | "
                f"{r['w_pi']:g} | {look} | {'yes' if r['reached'] else 'no'} | {tg} | {r['route']} | "
                f"{r['path_length_m']:.1f} | {r['collisions']} | {pct(r['task_unc_reduction'])} | "
                f"{pct(r.get('task_unc_reduction_obstacles'))} | "
                f"{pct(r.get('decisive_unc_reduction'))} | {pct(r.get('path_unc_reduction'))} | "
                f"{r['eig_acquired']:.3g} | {100 * r['slack_active_frac']:.0f}% | {r['min_h_s']:.4f} | "
                f"{r['infeasible_qp']} | {r['h_s_probe_initial']:.3f} -> {r['h_s_probe_final']:.3f} |\n")
    return out


def plot_one(scene: str, name: str, s: dict, out: Path, suffix: str) -> str:
    """One experiment's h_s, h_pi, h_eta and slacks against time (the paper's Figs. 2-6 layout)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(4, 1, figsize=(7, 7), sharex=True)
    t = np.array(s["t"])
    nan = lambda key: np.array([np.nan if a is None else a for a in s[key]], dtype=float)  # noqa: E731
    ax[0].plot(t, s["h_s"], color="tab:blue")
    ax[1].plot(t, nan("h_pi"), color="tab:green")
    ax[2].plot(t, nan("h_eta"), color="tab:olive")
    ax[3].plot(t, nan("delta_pi"), color="tab:green", label="delta_pi")
    ax[3].plot(t, nan("delta_eta"), ":", color="tab:olive", label="delta_eta")
    for a, lab in zip(ax, ("h_s [m]", "h_pi", "h_eta", "slack")):
        a.set_ylabel(lab)
        a.grid(alpha=0.3)
        a.axhline(0, color="k", lw=0.6)
    for tt in s.get("route_t", [])[1:]:
        for a in ax:
            a.axvline(tt, color="0.5", lw=0.6, ls="--")
    ax[3].legend(fontsize=7)
    ax[3].set_xlabel("t [s] (dashed: route switches)")
    fig.suptitle(f"{scene} / {name}", fontsize=10)
    fig.tight_layout()
    f = out / f"{scene}_{name}{suffix}.png"
    fig.savefig(f, dpi=100)
    plt.close(fig)
    return str(f)


def plot(scene: str, gt: SplatMap, height: float, all_series: dict, out: Path, stem: str) -> list[str]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    files = [plot_one(scene, name, sr, out, stem) for name, sr in all_series.items()]
    fig, ax = plt.subplots(4, 1, figsize=(8, 9), sharex=True)
    for name, s in all_series.items():
        t = np.array(s["t"])
        ax[0].plot(t, s["h_s"], label=name)
        for i, key in ((1, "h_pi"), (2, "h_eta")):
            v = np.array([np.nan if a is None else a for a in s[key]])
            if np.isfinite(v).any():
                ax[i].plot(t, v, label=name)
        for key, ls in (("delta_pi", "-"), ("delta_eta", ":")):
            v = np.array([np.nan if a is None else a for a in s[key]])
            if np.isfinite(v).any():
                ax[3].plot(t, v, ls, label=f"{name} {key}")
    for a, lab in zip(ax, ("h_s [m]", "h_pi", "h_eta", "slack")):
        a.set_ylabel(lab)
        a.grid(alpha=0.3)
    ax[0].axhline(0, color="k", lw=0.8)
    ax[1].axhline(0, color="k", lw=0.8)
    ax[0].legend(fontsize=7, ncol=3)
    ax[3].legend(fontsize=6, ncol=2)
    ax[3].set_xlabel("t [s]")
    fig.suptitle(f"{scene}: barriers and slacks")
    fig.tight_layout()
    f = out / f"{scene}_barriers{stem}.png"
    fig.savefig(f, dpi=110)
    plt.close(fig)
    files.append(str(f))

    names = list(all_series)
    fig, axes = plt.subplots(1, len(names), figsize=(3.2 * len(names), 3.4), squeeze=False)
    band = np.abs(gt.means[:, 2] - height) < 0.4
    for a, name in zip(axes[0], names):
        s = all_series[name]
        a.scatter(gt.means[band, 0], gt.means[band, 1], s=0.3, c="0.6")
        pts = np.c_[s["x"], s["y"]]
        segs = np.stack([pts[:-1], pts[1:]], 1)
        hp = np.array([np.nan if v is None else v for v in s["h_pi"]])[:-1]
        col = np.where(np.isnan(hp), "tab:blue", np.where(hp > 0, "tab:green", "tab:red"))
        for r in s.get("routes", []):  # the routes followed (planned rows), first to last
            rp = np.asarray(r).reshape(-1, 2)
            a.plot(rp[:, 0], rp[:, 1], "--", color="0.3", lw=0.7)
        a.add_collection(LineCollection(segs, colors=col, linewidths=2))
        a.set_title(name, fontsize=8)
        a.set_aspect("equal")
        a.set_xlim(min(pts[:, 0].min(), -2.5) - 0.5, max(pts[:, 0].max(), 2.5) + 0.5)
        a.set_ylim(pts[:, 1].min() - 1.5, pts[:, 1].max() + 1.5)
    fig.suptitle(f"{scene}: paths (green h_pi > 0, red h_pi <= 0, blue perception off)", fontsize=9)
    fig.tight_layout()
    f = out / f"{scene}_paths{stem}.png"
    fig.savefig(f, dpi=110)
    plt.close(fig)
    files.append(str(f))
    return files


_LOAD0 = list(os.getloadavg())


def main(cfg: Config) -> dict:
    torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))
    out = Path(cfg.out_dir)
    fig_dir = out / "plots"  # not kept in git: python -m benchmarks.plots case23 redraws them from series/
    res_dir = out
    fig_dir.mkdir(parents=True, exist_ok=True)
    res_dir.mkdir(parents=True, exist_ok=True)
    suffix = cfg.fig_suffix if cfg.fig_suffix is not None else (
        "" if cfg.stem == "case23" else "_" + cfg.stem.removeprefix("case23_"))
    rows, t_start = [], time.perf_counter()
    for scene in cfg.scenes:
        setup = SETUPS[scene]
        gt, height, maskable = load_setup(setup)
        all_series = {}
        for name in cfg.experiments:
            t0 = time.perf_counter()
            row, series = run(setup, EXPERIMENTS[name], cfg, gt, height, maskable)
            row["wall_s"] = round(time.perf_counter() - t0, 1)
            rows.append(row)
            all_series[name] = series
            _write(cfg, rows, res_dir, t_start)  # after every row: a stopped run keeps what it finished
            print(f"{scene:11s} {name:14s} reached={row['reached']} t={row['time_to_goal_s']} "
                  f"min_h_s={row['min_h_s']:.4f} infeasible={row['infeasible_qp']} "
                  f"unc_red={row['uncertainty_reduction']:.3f} eig={row['eig_acquired']:.3g} "
                  f"h_probe {row['h_s_probe_initial']:.4f}->{row['h_s_probe_final']:.4f} ({row['wall_s']} s)",
                  flush=True)
        (out / "series").mkdir(exist_ok=True)
        (out / "series" / f"{scene}_series{suffix}.json").write_text(json.dumps(all_series))
        if cfg.plots:
            plot(scene, gt, height, all_series, fig_dir, suffix)
        doc = _write(cfg, rows, res_dir, t_start)  # after every scene: a partial run leaves its rows
    return doc


def _write(cfg: Config, rows: list[dict], res_dir: Path, t_start: float) -> dict:
    doc = {"machine": machine(), "commit": RUN_COMMIT, "config": {**asdict(cfg), "dt": DT, "goal_tol": GOAL_TOL,
                                                                  "view": asdict(VIEW)},
           "loadavg": {"start": _LOAD0, "end": list(os.getloadavg())},
           "setups": {k: asdict(SETUPS[k]) for k in cfg.scenes}, "rows": rows,
           "wall_s": round(time.perf_counter() - t_start, 1)}
    dest = stem_path(res_dir, "case23", cfg.stem)
    archive_previous(dest)
    dest.write_text(json.dumps(doc, indent=1))
    dest.with_suffix(".md").write_text(f"# Case II/III results ({cfg.stem})\n\nmachine: {doc['machine']}  \n"
                                            f"commit: {doc['commit']}  \nbackend: {cfg.backend}\n\n{table(rows)}"
                                            f"\n## Planned rows (issue 15 fields)\n\n{planned_table(rows)}")
    return doc


def merge(stems: list[str], res_dir: Path, out_stem: str = "case23") -> dict:
    """One case23.json/.md from per-scene runs (each run's machine, commit, loadavg kept per part).
    A later part's row supersedes an earlier part's row of the same (scene, experiment), in its place:
    a rerun after a change replaces the stale row, and the part it came from names its commit."""
    parts = [json.loads(stem_path(res_dir, "case23", s).read_text()) for s in stems]
    latest: dict[tuple[str, str], dict] = {}
    for s, d in zip(stems, parts):
        for r in d["rows"]:
            latest[(r["scene"], r["experiment"])] = dict(r, part=s)
    rows = list(latest.values())  # dict order: where the key was first seen, with the last part's row
    doc = {"parts": [{k: d.get(k) for k in ("machine", "commit", "config", "wall_s", "loadavg")} | {"stem": s}
                     for s, d in zip(stems, parts)],
           "setups": {k: v for d in parts for k, v in d["setups"].items()}, "rows": rows}
    dest = stem_path(res_dir, "case23", out_stem)
    archive_previous(dest)
    dest.write_text(json.dumps(doc, indent=1))
    head = "".join(f"- {p['stem']}: commit {p['commit']}, {p['machine']}, loadavg {p.get('loadavg')}\n"
                   for p in doc["parts"])
    dest.with_suffix(".md").write_text(f"# Case II/III results ({out_stem}, merged)\n\n{head}\n{table(rows)}"
                                            f"\n## Planned rows (issue 15 fields)\n\n{planned_table(rows)}")
    return doc


def parse_args(argv: list[str] | None = None) -> Config:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="narrow_gap, 3 experiments, proxy directions (< ~90 s)")
    ap.add_argument("--scenes", nargs="+", default=None, choices=sorted(SETUPS))
    ap.add_argument("--experiments", nargs="+", default=None, choices=list(EXPERIMENTS))
    ap.add_argument("--backend", default=None, choices=["fisher", "proxy"])
    ap.add_argument("--obs-every", type=int, default=None)
    ap.add_argument("--dir-every", type=int, default=None)
    ap.add_argument("--max-steps", type=int, default=None)
    ap.add_argument("--out-dir", default=str(RESULTS / "case23"))
    ap.add_argument("--no-plots", action="store_true")
    ap.add_argument("--stem", default=None, help="output file stem (default case23, --quick case23_quick)")
    ap.add_argument("--fig-suffix", default=None, help="appended to the figure names (default: from the stem)")
    ap.add_argument("--merge", nargs="+", default=None, metavar="STEM",
                    help="only merge the named/<STEM>.json files of --out-dir into --stem's file (default latest)")
    a = ap.parse_args(argv)
    if a.quick:
        cfg = Config(scenes=("narrow_gap",), experiments=("caseII_q2", "off", "hard"), backend="proxy",
                     obs_every=20, dir_every=10, max_steps=200, stem="case23_quick")
    else:
        cfg = Config()
    cfg.out_dir = a.out_dir
    cfg.plots = not a.no_plots
    for name in ("scenes", "experiments"):
        if getattr(a, name):
            setattr(cfg, name, tuple(getattr(a, name)))
    cfg.merge = a.merge
    for name in ("backend", "obs_every", "dir_every", "max_steps", "stem", "fig_suffix"):
        if getattr(a, name) is not None:
            setattr(cfg, name, getattr(a, name))
    return cfg


if __name__ == "__main__":
    _cfg = parse_args()
    if _cfg.merge:
        merge(_cfg.merge, Path(_cfg.out_dir), _cfg.stem)
    else:
        main(_cfg)
    sys.exit(0)
