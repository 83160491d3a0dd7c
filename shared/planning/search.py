"""A* on the risk grid: 26-connected, cost = length * (1 + w_clear * shortfall of clearance).

The clearance term pushes routes to the middle of free space, away from the surfaces where
the safety filter would otherwise have to work; the heuristic (straight-line distance) stays
admissible because every step costs at least its length.
"""

from __future__ import annotations

import heapq
import math

import numba
import numpy as np


@numba.njit(cache=True)
def _astar(free, penalty, start, goal, res, max_expand, h_weight):  # type: ignore[no-untyped-def]
    nx, ny, nz = free.shape
    n = nx * ny * nz
    g = np.full(n, np.inf)
    parent = np.full(n, -1, dtype=np.int64)
    closed = np.zeros(n, dtype=np.bool_)
    s = (start[0] * ny + start[1]) * nz + start[2]
    t = (goal[0] * ny + goal[1]) * nz + goal[2]
    g[s] = 0.0
    heap = [(0.0, s)]
    expanded = 0
    gx, gy, gz = goal[0], goal[1], goal[2]
    while len(heap) > 0:
        f, v = heapq.heappop(heap)
        if closed[v]:
            continue
        closed[v] = True
        expanded += 1
        if v == t or expanded > max_expand:
            break
        k = v % nz
        j = (v // nz) % ny
        i = v // (ny * nz)
        for di in range(-1, 2):
            a = i + di
            if a < 0 or a >= nx:
                continue
            for dj in range(-1, 2):
                b = j + dj
                if b < 0 or b >= ny:
                    continue
                for dk in range(-1, 2):
                    if di == 0 and dj == 0 and dk == 0:
                        continue
                    c = k + dk
                    if c < 0 or c >= nz:
                        continue
                    if not free[a, b, c]:
                        continue
                    w = (a * ny + b) * nz + c
                    if closed[w]:
                        continue
                    step = res * math.sqrt(di * di + dj * dj + dk * dk)
                    cost = g[v] + step * (1.0 + 0.5 * (penalty[i, j, k] + penalty[a, b, c]))
                    if cost < g[w]:
                        g[w] = cost
                        parent[w] = v
                        hh = res * math.sqrt((a - gx) ** 2 + (b - gy) ** 2 + (c - gz) ** 2)
                        heapq.heappush(heap, (cost + h_weight * hh, w))
    if not closed[t]:
        return np.empty((0, 3), dtype=np.int64), expanded
    return _walk_back(parent, t, ny, nz), expanded


@numba.njit(cache=True, nogil=True)
def _walk_back(parent: np.ndarray,  # [nx ny nz] int64: the flat voxel each was reached from, -1 at the start
               t: int, ny: int, nz: int) -> np.ndarray:  # [K, 3] int64
    """The voxels from the start to flat voxel t, following parent back from t (A*'s path)."""
    count = 0
    v = t
    while v != -1:
        count += 1
        v = parent[v]
    out = np.empty((count, 3), dtype=np.int64)
    v = t
    for q in range(count - 1, -1, -1):
        out[q, 2] = v % nz
        out[q, 1] = (v // nz) % ny
        out[q, 0] = v // (ny * nz)
        v = parent[v]
    return out


def clearance_penalty(clearance: np.ndarray, clear_pref: float, w_clear: float) -> np.ndarray:
    """Per-voxel extra cost factor: w_clear * (1 - clearance / clear_pref), clipped to [0, w_clear]."""
    out: np.ndarray = w_clear * np.clip(1.0 - clearance / max(clear_pref, 1e-9), 0.0, 1.0)
    return out


def astar(free: np.ndarray, penalty: np.ndarray, start: tuple[int, int, int], goal: tuple[int, int, int],
          res: float, h_weight: float = 1.0, max_expand: int = 20_000_000) -> tuple[np.ndarray, int]:
    """Voxel path [K, 3] (int) from start to goal through `free` [nx, ny, nz] (empty if none),
    and the number of voxels expanded. A step costs its length times (1 + the mean `penalty`
    of its two voxels). h_weight > 1 inflates the heuristic (weighted A*: at most h_weight
    times the optimal cost, far fewer expansions)."""
    path, expanded = _astar(np.ascontiguousarray(free), np.ascontiguousarray(penalty),
                            np.asarray(start, dtype=np.int64), np.asarray(goal, dtype=np.int64), float(res),
                            int(max_expand), float(h_weight))
    return np.asarray(path), int(expanded)
