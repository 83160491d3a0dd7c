"""shared.perception.relevance: the payoff ahead (a view counts at a route point only if taken before the robot
got there) and arrival_ticks, on hand-made cases with known answers (issue 34, finding 2)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from shared.perception.relevance import arrival_ticks, decisive_set
from shared.safety.risk import avar_coeff

EPS, BETA, R_V, A_MAX = 0.75, 50.0, 0.15, 2.0
S_GEO = 1e-3


def _two_point_case() -> tuple:
    """Two route points 2 m apart, each with one splat beside it (rho = 0.1 m, inside the 0.2 m envelope at rest)
    and the other far (2 m): the two (point, splat) pairs carry equal weight c / (2 s)."""
    v0 = 0.1 ** 2
    c = avar_coeff(EPS)
    s = math.sqrt(S_GEO ** 2 + v0)
    d = R_V + c * s + 0.1
    mu = np.array([[0.0, d, 0.0], [2.0, d, 0.0]])
    cov = np.repeat((S_GEO ** 2 * np.eye(3))[None], 2, 0)
    route = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    ds = decisive_set(mu, cov, np.full(2, v0), route, np.zeros(2), eps=EPS, beta=BETA, r_v=R_V, a_max=A_MAX)
    return ds, v0


def test_pairs_sum_to_the_weights() -> None:
    ds, _ = _two_point_case()
    assert list(ds.ids) == [0, 1] and list(ds.pair_point) == [0, 1] and list(ds.pair_splat) == [0, 1]
    np.testing.assert_allclose(np.bincount(ds.pair_splat, ds.pair_weight), ds.weight, rtol=1e-12)
    np.testing.assert_allclose(ds.envelope, [0.2, 0.2])


def test_a_view_after_arrival_does_not_count() -> None:
    ds, v0 = _two_point_case()
    # the robot gets to point 0 at tick 10 and to point 1 at tick 30; views at ticks 0, 20 and 40
    arrival = np.array([10, 30])
    ticks = np.array([0, 20, 40])
    # view 1 (tick 20) resolves splat 0 (its point passed at 10) and view 2 (tick 40) splat 1 (passed at 30)
    late = np.array([[v0, v0], [0.0, v0], [0.0, 0.0]])
    assert ds.payoff(late[-1]) == pytest.approx(1.0)  # the final belief credits both
    assert ds.payoff_ahead(ticks, late, arrival) == 0.0  # neither was known in time
    # view 1 resolves splat 1 before the robot gets to point 1: half of the gain, in time
    in_time = np.array([[v0, v0], [v0, 0.0], [v0, 0.0]])
    assert ds.payoff_ahead(ticks, in_time, arrival) == pytest.approx(0.5, rel=1e-12)
    # a view in the arrival tick itself counts (the belief at that tick includes it)
    assert ds.payoff_ahead(np.array([10, 40]), np.array([[0.0, v0], [0.0, 0.0]]), arrival) == pytest.approx(0.5)
    # no view at or before an arrival: the prior there (no gain), not an error
    assert ds.payoff_ahead(np.array([25]), np.array([[0.0, 0.0]]), arrival) == pytest.approx(0.5)
    assert ds.payoff_ahead(np.array([35]), np.array([[0.0, 0.0]]), arrival) == 0.0


def test_no_view_at_all_is_the_prior() -> None:
    ds, _ = _two_point_case()
    assert ds.payoff_ahead(np.zeros(0), np.zeros((0, 2)), np.array([10, 30])) == 0.0


def test_payoff_ahead_rejects_bad_shapes() -> None:
    ds, v0 = _two_point_case()
    with pytest.raises(ValueError, match="pos_var_views"):
        ds.payoff_ahead(np.array([0]), np.full((1, 3), v0), np.array([0, 1]))
    with pytest.raises(ValueError, match="non-decreasing"):
        ds.payoff_ahead(np.array([5, 0]), np.full((2, 2), v0), np.array([0, 1]))


def test_arrival_ticks_first_inside_else_closest() -> None:
    path = np.array([[x, 0.0, 0.0] for x in np.arange(0.0, 3.01, 0.1)])  # one tick per 0.1 m
    pts = np.array([[1.0, 0.0, 0.0], [2.0, 0.5, 0.0], [5.0, 0.0, 0.0]])
    env = np.array([0.25, 0.25, 0.25])
    # point 0: first within 0.25 m at x = 0.8 (tick 8); point 1: never within (0.5 m off): closest at x = 2.0
    # (tick 20); point 2: beyond the path's end: closest at its last tick
    np.testing.assert_array_equal(arrival_ticks(path, pts, env), [8, 20, 30])
    with pytest.raises(ValueError, match="envelope"):
        arrival_ticks(path, pts, env[:2])
