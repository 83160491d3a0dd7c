"""The cells of one size class of a shared.safety.spatial_index.SpatialIndex that a query box
reaches: the one piece of arithmetic every class-grid walk shares (the barrier's gathers and
exact minimum, the segment slope, the planner's row queries), so that they all take the same
cells, to the bit.

Scalars in, scalars out, inline="always": numba inlines a scalar helper at no cost (a tuple of
arrays as an argument would be copied item by item, a reference count each). `_column_rows`: the
rows (CSR range) of a column of those cells.
"""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = ["_cell_box", "_column_rows"]


@numba.njit(cache=True, inline="always")
def _cell_box(x_lo: float, x_hi: float, y_lo: float, y_hi: float, z_lo: float, z_hi: float, R: float,
              o0: float, o1: float, o2: float, h: float, d0: int, d1: int, d2: int
              ) -> tuple[int, int, int, int, int, int]:
    """(ix0, ix1, iy0, iy1, iz0, iz1): the cells of a class grid (origin o, cell edge h, d0 x d1 x d2
    cells) that meet the box [x_lo, x_hi] x [y_lo, y_hi] x [z_lo, z_hi] grown by R on every side,
    clipped to the grid; a point query has x_lo = x_hi. Empty when ix1 < ix0, iy1 < iy0 or iz1 < iz0."""
    ix0 = max(0, int(math.floor((x_lo - R - o0) / h)))
    ix1 = min(d0 - 1, int(math.floor((x_hi + R - o0) / h)))
    iy0 = max(0, int(math.floor((y_lo - R - o1) / h)))
    iy1 = min(d1 - 1, int(math.floor((y_hi + R - o1) / h)))
    iz0 = max(0, int(math.floor((z_lo - R - o2) / h)))
    iz1 = min(d2 - 1, int(math.floor((z_hi + R - o2) / h)))
    return ix0, ix1, iy0, iy1, iz0, iz1


@numba.njit(cache=True, inline="always")
def _column_rows(cell_start: np.ndarray, off: int, d1: int, d2: int, ix: int, iy: int, iz0: int,  # CSR starts
                 iz1: int) -> tuple[int, int]:
    """[start, stop): the rows of cells (ix, iy, iz0..iz1) of a class grid whose cells begin at
    `off` in cell_start (d1 x d2 cells a layer; the rows of a cell are contiguous, cell after cell);
    none when iz1 < iz0. (A walk over a _cell_box needs no emptiness test of its own then: its
    loops over ix and iy are empty by themselves.)"""
    if iz1 < iz0:
        return 0, 0
    base = off + (ix * d1 + iy) * d2
    start: int = cell_start[base + iz0]
    stop: int = cell_start[base + iz1 + 1]
    return start, stop
