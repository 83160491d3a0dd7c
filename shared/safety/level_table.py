"""The backup rounds' table of the map's gradient bound at the level grid, one per barrier.

shared.safety.lipschitz.lipschitz_of(barrier)(level) bounds |grad h_s| wherever h_s >= level, with
levels rounded down to LEVEL_STEP and at most LEVEL_TOP. The rounds' kernels (shared.safety.segment_kernels)
cannot call it: they read this table (entry t: the level top_index - t, in steps) and hand back to
Python for an entry still NaN (shared.safety.barrier_segments' driver fills it and resumes).
SafetyBarrier.warm_up fills every entry at once (`fill_level_table`), so that no tick does.
(A barrier is `Any` here: shared.safety.interfaces names the barrier module, which imports this one.)
"""

from __future__ import annotations

import math
import weakref
from typing import Any

import numpy as np

from shared.safety.lipschitz import LEVEL_STEP, LEVEL_TOP, lipschitz_of

# (top, step, the index of top): lipschitz_of's levels, as the rounds' kernels read the table
LEVEL_GRID = (LEVEL_TOP, LEVEL_STEP, int(math.floor(LEVEL_TOP / LEVEL_STEP + 1e-9)))
_LEVEL_TABLES: weakref.WeakKeyDictionary[Any, np.ndarray] = weakref.WeakKeyDictionary()
LEVEL_TABLE_SIZE = 256  # levels LEVEL_STEP apart below LEVEL_TOP (grown when one falls below)


def level_table(barrier: Any) -> np.ndarray:
    """The barrier's table of lip at the level grid (`LEVEL_GRID`), NaN where not computed yet."""
    tab = _LEVEL_TABLES.get(barrier)
    return np.full(LEVEL_TABLE_SIZE, np.nan) if tab is None else tab


def keep_level_table(barrier: Any, tab: np.ndarray) -> None:
    _LEVEL_TABLES[barrier] = tab


def fill_level_table(barrier: Any) -> None:
    """Every level of the barrier's table computed now (SafetyBarrier.warm_up): otherwise the rounds' kernels
    hand back to Python for each level the first time a target falls on it (16 times on the first pass over
    indoor_500k's 12 legs), on ticks near surfaces, the slowest. Entry t is lip at the grid level
    (top_index - t) step, which lip rounds every target of that entry down to: the same values as filled
    one at a time (tests/safety/test_level_table.py)."""
    top, step, top_index = LEVEL_GRID
    lip = lipschitz_of(barrier)
    tab = level_table(barrier).copy()
    for t in range(len(tab)):
        if tab[t] != tab[t]:
            g = lip((top_index - t) * step)
            tab[t] = g if g == g else math.inf  # as the rounds' driver stores it
    keep_level_table(barrier, tab)
