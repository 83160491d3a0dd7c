"""SafetyBarrier.warm_up fills the backup rounds' table of the map's gradient bound at every level
(shared.safety.level_table.fill_level_table): each entry is what the rounds' driver would have stored
the first time a target fell on it (lip rounds every target of an entry down to its grid level), the
closed loop's decisions are bitwise those of a barrier that fills the table one level at a time, and
after warm_up the kernels never hand back to Python for a level."""

import math

import numpy as np
import pytest

import shared.safety.barrier_segments as barrier_segments
from benchmarks.barrier_room import room_map, states_near
from shared.params import Params
from shared.safety.barrier import SafetyBarrier
from shared.safety.dynamics import DoubleIntegrator3D
from shared.safety.filter import SafetyFilter
from shared.safety.level_table import (
    LEVEL_GRID,
    LEVEL_TABLE_SIZE,
    fill_level_table,
    keep_level_table,
    level_table,
)
from shared.safety.lipschitz import lipschitz_of
from shared.safety.nominal import pd_double_integrator
from shared.safety.segment_kernels import NEED_LEVEL

EPS, BETA, R_V = 0.75, 50.0, 0.15


@pytest.fixture(scope="module")
def room():
    return room_map(30_000, seed=5)


def test_every_entry_is_lip_at_the_targets_it_serves(room):
    bar = SafetyBarrier(room, EPS, BETA, R_V)
    fill_level_table(bar)
    tab = level_table(bar)
    assert tab.shape == (LEVEL_TABLE_SIZE,) and not np.isnan(tab).any()
    top, step, top_index = LEVEL_GRID
    other = SafetyBarrier(room, EPS, BETA, R_V)  # a barrier of its own: none of bar's memo
    lip = lipschitz_of(other)  # (which holds it weakly: `other` keeps it alive)
    for t in range(LEVEL_TABLE_SIZE):
        for frac in (0.0, 0.37, 0.999):  # anywhere in the entry's cell, as the kernel indexes targets
            target = (top_index - t + frac) * step
            j = math.floor(min(target, top) / step + 1e-9)  # segment_kernels' index of a target
            assert top_index - j == t, (t, frac)
            g = lip(target)
            assert tab[t] == (g if g == g else math.inf), (t, frac, tab[t], g)
    assert tab[0] == lip(10.0)  # every target above the top is the top's


def _loop(bar: SafetyBarrier, pts: np.ndarray, codes: list[int]) -> list[tuple]:
    model, prm = DoubleIntegrator3D(), Params()
    out = []
    for a, b in zip(pts[:4], pts[4:], strict=True):
        filt, x = SafetyFilter(model, bar, prm), model.state_from(a)
        for _ in range(80):
            res = filt.step(x, pd_double_integrator(x, b, prm))
            out.append((res.u.tobytes(), res.info["h_bk"], res.info["safety_mode"], res.info["shielded"]))
            x = model.step(x, res.u, 1.0 / prm.control_hz)
    return out


def test_a_filled_table_changes_no_decision_and_no_level_is_handed_back(room, monkeypatch):
    codes: list[int] = []
    for name in ("_segment_rounds", "_segment_low"):
        kernel = getattr(barrier_segments, name)

        def counted(*args, _kernel=kernel):
            code = _kernel(*args)
            codes.append(int(code))
            return code
        monkeypatch.setattr(barrier_segments, name, counted)
    pts = states_near(room, 8, seed=8, d_lo=0.05, d_hi=0.4)
    filled = SafetyBarrier(room, EPS, BETA, R_V)
    filled.warm_up()
    lazy = SafetyBarrier(room, EPS, BETA, R_V)
    lazy.warm_up()
    keep_level_table(lazy, np.full(LEVEL_TABLE_SIZE, np.nan))  # the table as it was before warm_up filled it
    codes.clear()
    got_lazy = _loop(lazy, pts, codes)
    assert codes.count(NEED_LEVEL) > 0  # the loop reaches levels a lazy table has to ask Python for
    codes.clear()
    got_filled = _loop(filled, pts, codes)
    assert len(codes) > 50 and NEED_LEVEL not in codes
    assert got_filled == got_lazy
