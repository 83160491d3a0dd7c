"""benchmarks.case23.own_path_payoff: the payoff ahead on the row's own flown path, rebuilt from the views'
change log, against the same payoff computed from full per-view pos_var arrays (issue 34)."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.case23 import MASK_AHEAD_M, Experiment, own_path_payoff
from shared.maps.splatmap import SplatMap
from shared.params import Params
from shared.perception.relevance import arrival_ticks, decisive_set, route_samples


def test_own_path_payoff_matches_full_arrays() -> None:
    p = Params()
    v0 = 0.1 ** 2
    # splats beside a straight 3 m path (0.45 m off: decisive at rest), one far away
    xs = [0.5, 1.0, 1.5, 2.0, 2.5]
    means = np.array([[x, 0.45, 0.0] for x in xs] + [[1.0, 5.0, 0.0]])
    n = len(means)
    m = SplatMap.from_activated(means=means, quats=np.tile([1.0, 0, 0, 0], (n, 1)), scales=np.full((n, 3), 0.01),
                                opacities=np.full(n, 0.9), rgb=np.full((n, 3), 0.5))
    path = np.array([[x, 0.0, 0.0] for x in np.linspace(0.0, 3.0, 61)])
    speed = np.full(len(path), 0.3)
    pv_prior = np.full(n, v0)
    # views at ticks 0, 20, 40 (one tick per 5 cm): the second resolves the splats ahead (2-4) and the far one,
    # the third the one behind (0): the points past x = 2 m, reached after tick 40, use the second's values
    ticks = np.array([0, 20, 40])
    log = [(np.zeros(0, dtype=np.int64), np.zeros(0)),
           (np.array([2, 3, 4, 5]), np.array([1e-4, 1e-4, 1e-4, 1e-4])),
           (np.array([0]), np.array([1e-4]))]
    own, got = own_path_payoff(m, pv_prior, path, speed, ticks, log, p)
    # the reference: full pos_var per view
    full = np.tile(pv_prior, (3, 1))
    full[1:, [2, 3, 4, 5]] = 1e-4
    full[2, 0] = 1e-4
    route, v = route_samples(path, speed)
    ref = decisive_set(m.means, m.covariances, pv_prior, route, v, eps=p.eps, beta=p.beta, r_v=p.r_v, a_max=p.a_max)
    want = ref.payoff_ahead(ticks, full[:, ref.ids], arrival_ticks(path, ref.points, ref.envelope))
    assert 5 not in own.ids.tolist() and len(own.ids) >= 4
    assert got == pytest.approx(want, rel=1e-12)
    # splat 1 is never resolved and splat 0 only after the robot passed it: less than the final belief's
    assert 0.0 < got < ref.payoff(full[-1])


def test_mask_from_outside_the_mask_is_refused() -> None:
    """A mask starting at or beyond MASK_AHEAD_M would have no route point at all."""
    with pytest.raises(ValueError, match="mask_from"):
        Experiment("x", mask_from=MASK_AHEAD_M)
    with pytest.raises(ValueError, match="mask_from"):
        Experiment("x", mask_from=-0.1)
    assert Experiment("x", mask_from=1.0).mask_from == 1.0
