"""Routes that looking can open (issue 32 item 3, shared.planning.lookpass): the decision on the
side_gap wall (a 0.8 m gap whose edges the prior makes uncertain: closed on the belief, open on the
means), and closed loops that take the gap only when looking has opened it, judged against the
ground truth at every tick and between ticks."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.look_then_pass import MAX_LOOKS, SIDE_GAP, Case, planner_factory, prior, run_case
from shared.maps.scenes import make_scene
from shared.params import Params
from shared.perception.belief import MapBelief, ViewPredictor, observe_pos_var
from shared.perception.eig import ViewModel
from shared.planning.lookpass import APPROACH_M, approach_poses, decide, stop_and_go_s

PRM = Params()
VIEW = ViewModel()
NO_VIEWS = 10 ** 6  # ticks: no views along travel, no periodic replans (only the decided look)


@pytest.fixture(scope="module")
def scene():
    return make_scene("side_gap")


def _decide(scene, sigma: float):
    belief = MapBelief(scene.map, prior(scene.map, sigma, SIDE_GAP), view=VIEW)
    h = scene.fly_height
    planner_for = planner_factory(PRM, h)

    return decide(planner_for, belief.map, np.array([-2.0, 0.0, h]), np.array([2.0, 0.0, h]), ViewPredictor(VIEW)), \
        belief, planner_for


def test_n_predicted_views_are_n_views_applied_one_after_the_other(scene):
    belief = MapBelief(scene.map, prior(scene.map, 0.15, SIDE_GAP), view=VIEW)
    pose, yaw = np.array([-1.0, 0.9, scene.fly_height]), 0.6
    predictor = ViewPredictor(VIEW)
    m = belief.map
    for _ in range(3):
        m = m.with_pos_var(observe_pos_var(m, VIEW.camera(pose, yaw))[0])
    predicted = predictor(belief.map, pose, yaw, 3)
    assert predictor.renders == 1
    np.testing.assert_allclose(predicted, m.pos_var, rtol=1e-5, atol=1e-12)
    assert (predicted < belief.map.pos_var).sum() > 100  # the view sees the gap's edges


def test_a_gap_closed_by_uncertainty_is_worth_a_look(scene):
    d, belief, planner_for = _decide(scene, 0.15)
    assert d.kind == "look_then_pass", d.reason
    assert len(d.passage) > 0 and np.all(np.abs(d.passage[:, 0]) < 0.6)  # the blocked samples are at the wall
    on_belief = planner_for(belief.map)
    assert float(on_belief.barrier.h(d.viewpoint)) >= on_belief.h_free  # a viewpoint the robot may reach
    assert np.min(on_belief.barrier.h_many(d.passage)) < on_belief.h_check  # closed on the belief
    # the prediction: after the approach's views (each stretch's from its first pose) and n_looks
    # views from the viewpoint, applied one by one, the passage reaches the planner's free level
    assert d.n_looks >= 1 and not d.on_approach
    for pose, n in approach_poses(d.route, APPROACH_M, 0.05 * PRM.v_max):
        for _ in range(n):
            belief.observe_pose(pose, d.yaw)
    for _ in range(d.n_looks):
        belief.observe_pose(d.viewpoint, d.yaw)
    on_after = planner_for(belief.map)
    assert np.min(on_after.barrier.h_many(d.passage)) >= on_after.h_free
    assert d.through is not None and d.through.ok and d.route is not None and d.route.ok
    assert d.lengths["look"] <= 0.8 * d.lengths["belief"]
    assert d.summary()["plan_kind"] == "look_then_pass"


def test_certain_edges_go_direct_and_a_deep_prior_falls_back(scene):
    d, *_ = _decide(scene, 0.01)  # the gap is open on the belief: nothing to look at
    assert d.kind == "direct" and d.route is not None and d.route.ok
    d, *_ = _decide(scene, 0.5)  # one view does not open it: the long way, with the reason
    assert d.kind == "fallback" and d.route is not None and d.route.ok and "would open" in d.reason, d.reason


def test_the_robot_looks_then_passes_and_the_ground_truth_holds():
    (row,) = run_case(Case("side_gap", "side_gap", 0.15, SIDE_GAP, (-2.0, 0.0), (2.0, 0.0), max_steps=700),
                      obs_every=NO_VIEWS, replan_every=NO_VIEWS, experiments=("look",))
    assert row["plan_kind"] == "look_then_pass" and row["looked"]
    assert row["reached"] and row["through_gap"], row
    # the approach's views count: it opens (the views at the viewpoint alone: not in MAX_LOOKS, the
    # benchmark's look_stop row), within 2 of the views the decision predicted on top of the approach's
    assert row["opened_on"] in ("approach", "hold") and row["views_at_viewpoint"] < MAX_LOOKS, row
    assert abs(row["views_at_viewpoint"] - row["decision"]["n_looks"]) <= 2, row
    assert row["collisions"] == 0 and row["min_clearance_truth"] >= 0.0, row  # every tick and 4 points between
    assert row["min_h_belief"] >= 0.0, row  # the filter on the belief as it was at each tick


def test_a_passage_that_stays_closed_after_the_look_is_never_entered():
    """A predictor that wrongly says the view clears every variance: the robot goes to look, the
    belief still blocks the gap, and the replan takes the long way round the wall."""
    (row,) = run_case(Case("wrong", "side_gap", 0.5, SIDE_GAP, (-2.0, 0.0), (2.0, 0.0), predictor="clears_all",
                           max_steps=900), obs_every=NO_VIEWS, replan_every=NO_VIEWS, experiments=("look",))
    assert row["plan_kind"] == "look_then_pass" and row["looked"]
    assert row["reached"] and not row["through_gap"], row
    assert row["collisions"] == 0 and row["min_clearance_truth"] >= 0.0, row


def test_a_stop_at_the_viewpoint_costs_the_trackers_arrival_and_the_restart():
    # v 0.5 m/s, kp 1/s: from d0 = 0.5 m to 0.15 m in ln(0.5 / 0.15) s against 0.7 s at cruise,
    # and 0.5 / (2 * 2) s more to re-accelerate
    assert stop_and_go_s(0.5, 1.0, 2.0, 0.15) == pytest.approx(np.log(0.5 / 0.15) - 0.7 + 0.125)
    assert stop_and_go_s(0.5, 1.0, 2.0, 0.6) == pytest.approx(0.125)  # arrives before it slows: the restart only
    d, *_ = _decide(scene_map := make_scene("side_gap"), 0.15)
    assert d.kind == "look_then_pass"
    stop = decide(planner_factory(PRM, scene_map.fly_height), MapBelief(
        scene_map.map, prior(scene_map.map, 0.15, SIDE_GAP), view=VIEW).map, np.array([-2.0, 0.0, 0.6]),
        np.array([2.0, 0.0, 0.6]), ViewPredictor(VIEW), approach_m=0.0)
    assert not stop.on_approach and stop.lengths["look"] >= d.lengths["look"] - 1e-9
    # the stop's cost is in the look's length: routes + stop_and_go_s v + n T v
    assert stop.lengths["look"] > stop.route.length + stop.through.length + 0.5 * stop_and_go_s(0.5, 1.0, 2.0, 0.15)
