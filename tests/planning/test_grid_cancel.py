"""A risk-grid build with a cancel hook (issue 33 item 4: the planner coalesces parameter storms):
accumulated chunk by chunk it is the same grid, value for value, and it stops with BuildCancelled
as soon as the hook says so, between two chunks, leaving the planner's grid as it was."""

from __future__ import annotations

import numpy as np
import pytest

from shared.maps.scenes import make_scene
from shared.params import Params
from shared.planning import grid as gridmod
from shared.planning.grid import BuildCancelled, build_risk_grid
from shared.planning.path import Planner


def test_chunked_build_is_the_same_grid_and_stops_when_cancelled(monkeypatch: pytest.MonkeyPatch) -> None:
    m = make_scene("tiny").map
    prm = Params()
    lo, hi = m.means.min(0) - 1.0, m.means.max(0) + 1.0
    whole = build_risk_grid(m, prm.eps, prm.beta, prm.r_v, lo, hi, 0.1, 0.2)
    monkeypatch.setattr(gridmod, "_CHUNK_ROWS", 100)  # 1708 splats: 18 chunks
    asked = []
    chunked = build_risk_grid(m, prm.eps, prm.beta, prm.r_v, lo, hi, 0.1, 0.2,
                              cancelled=lambda: bool(asked.append(1)))
    assert len(asked) == -(-len(m) // 100)
    np.testing.assert_array_equal(chunked.h, whole.h)  # the same sums in the same order
    asked.clear()
    with pytest.raises(BuildCancelled, match="after 600 of 1708 rows"):
        build_risk_grid(m, prm.eps, prm.beta, prm.r_v, lo, hi, 0.1, 0.2, cancelled=lambda: len(asked) > 5
                        or bool(asked.append(1)))
    planner = Planner(m, prm, None)  # type: ignore[arg-type]  # (no barrier: only its grid is built)
    with pytest.raises(BuildCancelled):
        planner.grid_for(m.means[:1].astype(np.float64), cancelled=lambda: True)
    assert planner.grid is None  # a cancelled build leaves the planner without a half-built grid
