"""The controller's goal bookkeeping without any transport (shared.planning.goals.GoalBook)."""

import numpy as np
import pytest

from shared.params import Params
from shared.planning.goals import GOAL_STATUSES, GoalBook
from shared.planning.path import Plan, arc_length, speed_profile
from shared.safety.dynamics import DoubleIntegrator3D, Unicycle
from shared.wire.codec import GOAL_STATUSES as WIRE_GOAL_STATUSES

PRM = Params()


def straight_plan(a, b, n=41) -> Plan:
    pts = np.linspace(a, b, n)
    return Plan(True, "", "", pts, arc_length(pts), speed_profile(pts, PRM.v_max, PRM.a_max, 0.5), 0.3, 1.0, 0.0, 0)


def make_book():
    seen = []
    book = GoalBook(DoubleIntegrator3D(), lambda g: seen.append((g.id, g.status, g.reason)), stall_s=5.0)
    return book, seen


def test_statuses_match_the_wire():
    assert set(GOAL_STATUSES) == set(WIRE_GOAL_STATUSES)


def test_planning_then_active_then_reached():
    book, seen = make_book()
    g = book.set("g1", [2.0, 0.0, 1.0], None, 0.2)
    assert g.status == "planning"
    x = np.array([0.0, 0, 1.0, 0, 0, 0])
    u, replan = book.reference(x, PRM)
    np.testing.assert_allclose(u, 0.0)  # holds while planning
    assert book.planned("g1", straight_plan([0, 0, 1.0], [2.0, 0, 1.0]), 1, PRM)
    assert g.status == "active" and g.plan_version == 1
    u, replan = book.reference(x, PRM)
    assert u[0] > 0 and not replan  # moves along the plan
    assert not book.planned("g1", straight_plan([0, 0, 1.0], [2.0, 0, 1.0]), 1, PRM)  # not newer: ignored
    book.reference(np.array([1.95, 0, 1.0, 0.01, 0, 0]), PRM)
    assert g.status == "reached"
    assert [s for _, s, _ in seen] == ["planning", "active", "reached"]


def test_bad_input_changes_nothing():
    book, seen = make_book()
    for bad in ([1.0, 2.0], [np.nan, 0.0, 0.0], "here"):
        with pytest.raises(ValueError, match="position"):
            book.set("g", bad, None, 0.2)
    with pytest.raises(ValueError, match="tolerance"):
        book.set("g", [0.0, 0.0, 1.0], None, -1.0)
    assert book.goal is None and not seen


def test_a_failed_plan_makes_the_goal_unreachable_and_the_robot_holds():
    book, _ = make_book()
    g = book.set("g1", [2.0, 0.0, 1.0], None, 0.2)
    failed = Plan(False, "no_path", "enclosed", np.empty((0, 3)), np.empty(0), np.empty(0), np.nan, 1.0, 0.0, 0)
    assert book.planned("g1", failed, 1, PRM)
    assert g.status == "unreachable" and "no_path" in g.reason
    u, _ = book.reference(np.array([0.0, 0, 1.0, 0.3, 0, 0]), PRM)
    assert u[0] < 0  # the brake, against the velocity


def test_a_new_goal_cancels_the_old_and_cancel_needs_the_right_id():
    book, seen = make_book()
    book.set("g1", [2.0, 0.0, 1.0], None, 0.2)
    book.set("g2", [3.0, 0.0, 1.0], None, 0.2)
    assert ("g1", "canceled", "replaced by a new goal") in seen
    with pytest.raises(ValueError, match="id"):
        book.cancel("g1")
    assert book.cancel("g2").status == "canceled"


def test_straying_asks_for_a_new_route_at_most_once_a_second():
    book, _ = make_book()
    book.set("g1", [2.0, 0.0, 1.0], None, 0.2)
    book.planned("g1", straight_plan([0, 0, 1.0], [2.0, 0, 1.0]), 1, PRM)
    off = np.array([0.5, 1.0, 1.0, 0, 0, 0])  # 1 m beside the plan
    _, first = book.reference(off, PRM, now=100.0)
    _, again = book.reference(off, PRM, now=100.5)
    _, later = book.reference(off, PRM, now=101.2)
    assert first and not again and later


def test_no_progress_aborts_the_goal():
    book, seen = make_book()
    g = book.set("g1", [2.0, 0.0, 1.0], None, 0.2)
    book.planned("g1", straight_plan([0, 0, 1.0], [2.0, 0, 1.0]), 1, PRM)
    x = np.array([0.0, 0, 1.0, 0, 0, 0])
    book.reference(x, PRM, now=g.t_best)
    book.reference(x, PRM, now=g.t_best + 6.0)
    assert g.status == "aborted" and "stalled" in g.reason


def test_planar_goals_take_the_model_height():
    book = GoalBook(Unicycle(height=0.7))
    g = book.set("g", [1.0, 2.0, 5.0], None, 0.2)
    assert g.position[2] == 0.7
