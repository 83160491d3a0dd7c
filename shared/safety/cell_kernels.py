"""The cells of one size class of a shared.safety.spatial_index.SpatialIndex that a query box
reaches: the one piece of arithmetic every class-grid walk shares (the barrier's gathers and
exact minimum, the segment slope, the planner's row queries), so that they all take the same
cells, to the bit.

Scalars in, scalars out, inline="always": numba inlines a scalar helper at no cost (a tuple of
arrays as an argument is copied item by item, a reference count each; inline helpers with array
arguments in the per-splat loop, a row's distance and the store of its rho, measured 8-18 % slower
evaluations, so the walks keep those lines in place).
"""

from __future__ import annotations

import math

import numba

__all__ = ["_cell_box"]


@numba.njit(cache=True, inline="always")
def _cell_box(x_lo: float, x_hi: float, y_lo: float, y_hi: float, z_lo: float, z_hi: float, R: float,
              o0: float, o1: float, o2: float, h: float, d0: int, d1: int, d2: int
              ) -> tuple[int, int, int, int, int, int]:
    """(ix0, ix1, iy0, iy1, iz0, iz1): the cells of a class grid (origin o, cell edge h, d0 x d1 x d2
    cells) that meet the box [x_lo, x_hi] x [y_lo, y_hi] x [z_lo, z_hi] grown by R on every side,
    clipped to the grid; a point query has x_lo = x_hi. Empty when ix1 < ix0, iy1 < iy0 or iz1 < iz0;
    an empty z range comes back as (0, -1), so that a walk over the columns (empty by themselves when
    x or y is) may read the CSR starts cell_start[base + iz0] and cell_start[base + iz1 + 1] (equal
    then) without a test of its own."""
    ix0 = max(0, int(math.floor((x_lo - R - o0) / h)))
    ix1 = min(d0 - 1, int(math.floor((x_hi + R - o0) / h)))
    iy0 = max(0, int(math.floor((y_lo - R - o1) / h)))
    iy1 = min(d1 - 1, int(math.floor((y_hi + R - o1) / h)))
    iz0 = max(0, int(math.floor((z_lo - R - o2) / h)))
    iz1 = min(d2 - 1, int(math.floor((z_hi + R - o2) / h)))
    if iz1 < iz0:
        return ix0, ix1, iy0, iy1, 0, -1
    return ix0, ix1, iy0, iy1, iz0, iz1

