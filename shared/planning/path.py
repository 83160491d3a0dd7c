"""Plans: from a start to a goal through the free space of the risk grid, checked against the
exact barrier, smooth, with a speed profile the robot can follow within v_max and a_max.

    planner = Planner(splat_map, params, barrier)           # grid built lazily, cached
    plan = planner.plan(start, goal)                       # Plan(ok=True, points, speed, ...)
    plan.ok or plan.reason                                 # "goal_in_obstacle", "no_path", ...

Steps: A* over the grid's free voxels (h >= h_free, with a clearance cost), string pulling
(longest straight segments whose trilinear h stays >= h_free), corner smoothing that is kept
only where it stays free, resampling every `ds`, then a speed profile
v(s) <= min(v_max, sqrt(a_lat / kappa(s))) with |dv/dt| <= a_tan forwards and backwards (stop
at the goal). Finally the exact barrier h_s (the filter's) is evaluated along the samples;
a sample below h_margin + clearance_check blocks its voxels and the search runs again.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from scipy import ndimage

from shared.maps.splatmap import SplatMap
from shared.params import Params
from shared.planning.grid import GridSource, RiskGrid, build_risk_grid
from shared.planning.lazyfield import LazyFree, LazyRiskField
from shared.planning.search import astar, clearance_penalty
from shared.safety.interfaces import Barrier
from shared.safety.lipschitz import certify_path
from shared.safety.spatial_index import SpatialIndex

Reason = Literal["", "goal_in_obstacle", "start_in_obstacle", "no_path", "outside_grid", "outside_map"]
REASONS = ("", "goal_in_obstacle", "start_in_obstacle", "no_path", "outside_grid", "outside_map")
Field = RiskGrid | LazyRiskField  # the full grid, or the lazy field (evaluated where the search reads)
MAX_PLAN_SAMPLES = 200_000  # 10 km at 5 cm: a bound on what a plan message may carry


@dataclass(frozen=True)
class PlanOptions:
    res: float = 0.1  # voxel edge [m]
    clearance_free: float = 0.10  # a voxel is free when h >= h_margin + this [m]
    clearance_check: float = 0.04  # every plan sample has exact h_s >= h_margin + this [m]
    clearance_pref: float = 0.35  # voxels closer than this to blocked ones cost more [m]
    w_clear: float = 3.0  # cost weight of that shortfall
    pad: float = 2.0  # the grid covers the map's splats and start/goal, plus this [m]
    z_band: float = 1.5  # 3D: the grid spans start/goal heights -+ this (an altitude band) [m]
    h_weight: float = 1.5  # weighted A*: routes at most this much costlier than optimal
    ds: float = 0.05  # sample spacing of the plan [m]
    smooth_m: float = 0.25  # corner-smoothing length [m]
    a_lat_frac: float = 0.5  # share of a_max for turning; the rest for speeding up / braking
    repairs: int = 4  # searches after exact-check failures
    start_snap: float = 0.6  # a start in a blocked voxel joins the nearest free one this close [m]
    lazy: bool = False  # the risk field evaluated only where the search goes (shared.planning.lazyfield)


@dataclass
class Plan:
    ok: bool
    reason: Reason
    detail: str
    points: np.ndarray  # [K, 3] positions every ds [m] (empty when not ok)
    s: np.ndarray  # [K] arc length [m]
    speed: np.ndarray  # [K] speed profile [m/s]
    h_min: float  # min exact h_s over the samples [m] (nan when not ok)
    plan_ms: float  # search + post-processing + exact check (grid build excluded)
    grid_ms: float  # grid build (0 when cached)
    expanded: int
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def length(self) -> float:
        return float(self.s[-1]) if len(self.s) else 0.0

    def to_body(self) -> dict[str, Any]:
        """A plain dict of numbers and arrays (what the planner service publishes)."""
        return {"ok": self.ok, "reason": self.reason, "detail": self.detail, "points": self.points,
                "s": self.s, "speed": self.speed, "h_min": self.h_min, "plan_ms": self.plan_ms,
                "grid_ms": self.grid_ms, "expanded": self.expanded}

    @classmethod
    def from_body(cls, body: dict[str, Any]) -> Plan:
        """The inverse of to_body, checked: ValueError naming the field for anything malformed."""
        ok = body.get("ok")
        if not isinstance(ok, bool):
            raise ValueError(f"ok: expected a bool, got {ok!r}")
        reason, detail = body.get("reason", ""), body.get("detail", "")
        if not isinstance(reason, str) or not isinstance(detail, str):
            raise ValueError("reason, detail: expected strings")
        if not ok:
            known: Reason = reason if reason in REASONS else "no_path"  # type: ignore[assignment]
            return _failed(known, detail[:500], time.perf_counter(), 0.0)
        pts = np.asarray(body.get("points"), dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or not 1 <= len(pts) <= MAX_PLAN_SAMPLES:
            raise ValueError(f"points: expected [K, 3] with 1 <= K <= {MAX_PLAN_SAMPLES}, got shape {pts.shape}")
        s = np.asarray(body.get("s"), dtype=np.float64)
        speed = np.asarray(body.get("speed"), dtype=np.float64)
        for name, arr in (("s", s), ("speed", speed)):
            if arr.shape != (len(pts),):
                raise ValueError(f"{name}: expected shape ({len(pts)},), got {arr.shape}")
        if not (np.isfinite(pts).all() and np.isfinite(s).all() and np.isfinite(speed).all()):
            raise ValueError("points, s, speed: expected finite numbers")
        if np.any(np.diff(s) < 0) or np.any(speed < 0):
            raise ValueError("s must not decrease and speed must not be negative")
        return cls(True, "", "", pts, s, speed, float(body.get("h_min", math.nan)), float(body.get("plan_ms", 0.0)),
                   float(body.get("grid_ms", 0.0)), int(body.get("expanded", 0)))


def _failed(reason: Reason, detail: str, t0: float, grid_ms: float, expanded: int = 0) -> Plan:
    e = np.empty((0, 3))
    return Plan(False, reason, detail, e, np.empty(0), np.empty(0), math.nan,
                (time.perf_counter() - t0) * 1e3 - grid_ms, grid_ms, expanded)


def resample(points: np.ndarray, ds: float) -> np.ndarray:
    """The polyline [K, 3] resampled every ds along its length (ends kept)."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        return points[:1].copy()
    n = max(int(math.ceil(s[-1] / ds)), 1)
    t = np.linspace(0.0, s[-1], n + 1)
    return np.stack([np.interp(t, s, points[:, d]) for d in range(3)], axis=1).astype(np.float64)


def arc_length(points: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])


def curvature(points: np.ndarray) -> np.ndarray:
    """Discrete curvature [K] (circle through neighbours; 0 at the ends) [1/m]."""
    k = np.zeros(len(points))
    if len(points) < 3:
        return k
    a, b, c = points[:-2], points[1:-1], points[2:]
    ab, bc, ac = (np.linalg.norm(b - a, axis=1), np.linalg.norm(c - b, axis=1), np.linalg.norm(c - a, axis=1))
    cross = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    k[1:-1] = 2.0 * cross / np.maximum(ab * bc * ac, 1e-12)
    return k


def speed_profile(points: np.ndarray, v_max: float, a_max: float, a_lat_frac: float) -> np.ndarray:
    """v(s) <= min(v_max, sqrt(a_lat / kappa)), |v dv/ds| <= a_tan, v = 0 at the end."""
    s = arc_length(points)
    a_lat, a_tan = a_lat_frac * a_max, (1.0 - a_lat_frac) * a_max
    kap = ndimage.maximum_filter1d(curvature(points), size=5)  # look a little around each sample
    v = np.minimum(v_max, np.sqrt(a_lat / np.maximum(kap, 1e-9)))
    v[-1] = 0.0
    for i in range(len(v) - 2, -1, -1):  # braking towards later limits
        v[i] = min(v[i], math.sqrt(v[i + 1] ** 2 + 2.0 * a_tan * (s[i + 1] - s[i])))
    for i in range(1, len(v)):  # speeding up from earlier ones
        v[i] = min(v[i], math.sqrt(v[i - 1] ** 2 + 2.0 * a_tan * (s[i] - s[i - 1])))
    return np.asarray(v, dtype=np.float64)


class Planner:
    """Plans on one map with one parameter set; the grid is built once per region and reused.

    `barrier` is the filter's evaluator (anything with `.h(p)`), used for the exact check.
    `height`: a planar model's fly height (the grid is one voxel thick there), None for 3D.
    """

    def __init__(self, splat_map: SplatMap, params: Params, barrier: Barrier, height: float | None = None,
                 options: PlanOptions | None = None,
                 grid_source: GridSource | SpatialIndex | None = None) -> None:
        if len(splat_map) == 0:
            raise ValueError("splat_map: the map has no splats")
        self.map = splat_map
        self.params = params
        self.barrier = barrier
        self.height = height
        self.opt = options or PlanOptions()
        self.h_free = params.h_margin + self.opt.clearance_free
        self.h_check = params.h_margin + self.opt.clearance_check
        self._grid: Field | None = None
        self._penalty = np.empty(0)
        self.grid_source = grid_source  # the rows the grid is built from (None: the map's)
        if isinstance(grid_source, SpatialIndex) and grid_source.n_splats == len(splat_map):
            # this map's index has the means' bounds already (a pass over 6M means costs 0.4 s of a swap)
            self._map_lo, self._map_hi = grid_source.lo_all.copy(), grid_source.hi_all.copy()
        else:
            means = splat_map.means.astype(np.float64)
            self._map_lo, self._map_hi = means.min(axis=0), means.max(axis=0)

    # ------------------------------------------------------------------ grid
    def grid_for(self, points: np.ndarray,
                 cancelled: Callable[[], bool] | None = None) -> tuple[Field, float]:
        """A grid covering the map and `points` [K, 3] (rebuilt only when they fall outside);
        `cancelled`: build_risk_grid's (BuildCancelled when it says yes, the grid left as it was)."""
        pts = np.atleast_2d(points)
        g = self._grid
        if g is not None and all(g.index_of(p) is not None for p in pts):
            return g, 0.0
        pad = self.opt.pad
        lo = np.minimum(self._map_lo, pts.min(axis=0)) - pad
        hi = np.maximum(self._map_hi, pts.max(axis=0)) + pad
        if self.height is not None:
            lo[2] = hi[2] = self.height
        else:
            lo[2] = max(lo[2], pts[:, 2].min() - self.opt.z_band)
            hi[2] = min(hi[2], pts[:, 2].max() + self.opt.z_band)
        prm = self.params
        t0 = time.perf_counter()
        src = self.grid_source if self.grid_source is not None else self.map
        if self.opt.lazy:  # nothing evaluated yet: the plans evaluate what they read
            ix = src if isinstance(src, SpatialIndex) else getattr(self.barrier, "index", None)
            lazy = LazyRiskField(ix if isinstance(ix, SpatialIndex) else SpatialIndex(self.map), prm.eps, prm.beta,
                                 prm.r_v, lo, hi, self.opt.res, self.h_free, clearance_pref=self.opt.clearance_pref,
                                 w_clear=self.opt.w_clear)
            self.set_grid(lazy)
            return lazy, (time.perf_counter() - t0) * 1e3
        g = build_risk_grid(src, prm.eps, prm.beta, prm.r_v, lo, hi, self.opt.res, self.h_free, cancelled=cancelled)
        self.set_grid(g)
        return g, (time.perf_counter() - t0) * 1e3

    @property
    def grid(self) -> Field | None:
        return self._grid

    def set_grid(self, g: Field, penalty: np.ndarray | None = None) -> None:
        """Use grid `g` (e.g. one updated from the previous map version's); `penalty`: its
        clearance penalty when known (the same free voxels as a grid whose penalty it is)."""
        if isinstance(g, LazyRiskField):  # (its penalties are evaluated with it)
            self._penalty, self._grid = np.empty(0), g
            return
        self._penalty = penalty if penalty is not None else clearance_penalty(
            g.clearance(), self.opt.clearance_pref, self.opt.w_clear)
        self._grid = g

    @property
    def penalty(self) -> np.ndarray:
        return self._penalty

    # ------------------------------------------------------------------ plan
    def plan(self, start: np.ndarray, goal: np.ndarray) -> Plan:
        t0 = time.perf_counter()
        start = np.asarray(start, dtype=np.float64).copy()
        goal = np.asarray(goal, dtype=np.float64).copy()
        for name, p in (("start", start), ("goal", goal)):
            if p.shape != (3,) or not np.all(np.isfinite(p)):
                raise ValueError(f"{name}: expected 3 finite coordinates, got {p.tolist()}")
        if self.height is not None:
            start[2] = goal[2] = self.height
        pad = self.opt.pad
        if np.any(goal < self._map_lo - pad) or np.any(goal > self._map_hi + pad):
            return _failed("outside_map", f"the goal {np.round(goal, 3).tolist()} is outside the map's bounds "
                           f"{np.round(self._map_lo - pad, 2).tolist()} .. {np.round(self._map_hi + pad, 2).tolist()} "
                           f"(splat centres -+ {pad} m)", t0, 0.0)
        h_goal = float(self.barrier.h(goal))
        grid, grid_ms = self.grid_for(np.stack([start, goal]))
        if h_goal < self.h_check:
            return _failed("goal_in_obstacle", f"the goal is inside the risk margin of the map "
                           f"(h_s = {h_goal:.3f} m < {self.h_check:.3f} m)", t0, grid_ms)
        free = LazyFree(grid) if isinstance(grid, LazyRiskField) else grid.free.copy()
        gi = grid.index_of(goal)
        si = grid.index_of(start)
        if gi is None or si is None:  # pragma: no cover - the grid covers both by construction
            return _failed("outside_grid", "start or goal outside the planning grid", t0, grid_ms)
        if not free[gi]:
            # the exact barrier says free, the voxel centre does not: join the best voxel next to it
            gi = self._snap(grid, free, gi, 1.5 * grid.res)
            if gi is None:
                return _failed("goal_in_obstacle", f"the goal is free (h_s = {h_goal:.3f} m) but no voxel "
                               f"within {1.5 * grid.res:.2f} m of it has h >= {self.h_free:.3f} m", t0, grid_ms)
        prefix = [start]
        if not free[si]:
            si2 = self._snap(grid, free, si, self.opt.start_snap)
            if si2 is None:
                return _failed("start_in_obstacle", f"no free voxel within {self.opt.start_snap} m of the start "
                               f"(h >= {self.h_free:.3f} m)", t0, grid_ms)
            si = si2
        expanded_total = 0
        penalty = self._penalty
        for attempt in range(self.opt.repairs + 1):
            if isinstance(free, LazyFree):
                vox, expanded = free.search(si, gi, self.opt.h_weight)
            elif attempt:  # blocked samples changed the free set
                penalty = clearance_penalty(ndimage.distance_transform_edt(free) * grid.res,
                                            self.opt.clearance_pref, self.opt.w_clear)
            if not isinstance(free, LazyFree):
                vox, expanded = astar(free, penalty, si, gi, grid.res, self.opt.h_weight)
            expanded_total += expanded
            if len(vox) == 0:
                return _failed("no_path", "the goal is not connected to the start through free space "
                               f"(h >= {self.h_free:.3f} m)" + (" after blocking samples that failed the exact "
                               "check" if attempt else ""), t0, grid_ms, expanded_total)
            pts = grid.centre(vox)
            pts = np.concatenate([np.array(prefix), pts[1:] if len(pts) > 1 else pts, goal[None]])
            pts = self._string_pull(grid, pts)
            pts = self._smooth(grid, pts)
            h_exact = np.asarray(self.barrier.h_many(pts), dtype=np.float64)
            bad = h_exact < self.h_check
            # between the samples: h_s >= h_margin proved from the map's gradient bound, or refined
            # (shared.safety.lipschitz.certify_path); an interval it cannot prove fails both its ends
            cert = certify_path(self.barrier, pts, h_exact, self.params.h_margin)
            if math.isfinite(cert.lip):
                unproved = cert.bad.copy()
                unproved[0] &= h_exact[0] >= self.h_check  # a start in the margin: the filter's to handle
                bad[:-1] |= unproved
                bad[1:] |= unproved
            bad[0] = False  # the robot is where it is; the filter handles a start in the margin
            if not bad.any():
                speed = speed_profile(pts, self.params.v_max, self.params.a_max, self.opt.a_lat_frac)
                h_min = float(h_exact[1:].min() if len(pts) > 1 else h_exact[0])
                return Plan(True, "", "", pts, arc_length(pts), speed, h_min,
                            (time.perf_counter() - t0) * 1e3 - grid_ms, grid_ms, expanded_total,
                            info={"repairs": attempt, "n_samples": len(pts), "between_lower_bound": cert.lower_bound,
                                  "between_samples": cert.n_new, "between_lip": cert.lip,
                                  "between_proved": math.isfinite(cert.lip) and not cert.bad[1:].any()})
            for p in pts[bad]:  # block the voxels around each failing sample and search again
                ijk = np.rint((p - grid.lo) / grid.res).astype(np.int64)
                sl = tuple(slice(max(int(c) - 1, 0), int(c) + 2) for c in ijk)
                free[sl] = False
            free[si] = True
            free[gi] = True
        return _failed("no_path", f"every route found came closer than h_s = {self.h_check:.3f} m to the map "
                       f"({self.opt.repairs} repairs)", t0, grid_ms, expanded_total)

    @staticmethod
    def _snap(grid: Field, free: np.ndarray | LazyFree, ijk: tuple[int, int, int],
              radius: float) -> tuple[int, int, int] | None:
        r = max(int(math.ceil(radius / grid.res)), 1)
        sl = tuple(slice(max(c - r, 0), c + r + 1) for c in ijk)
        sub = free[sl]
        if not sub.any():
            return None
        off = np.array([s.start for s in sl])
        cand = np.argwhere(sub) + off
        d = np.linalg.norm(cand - np.array(ijk), axis=1) * grid.res
        h = grid.h[tuple(cand.T)]
        ok = d <= radius
        if not ok.any():
            return None
        k = int(np.argmax(np.where(ok, h - d, -np.inf)))
        return int(cand[k, 0]), int(cand[k, 1]), int(cand[k, 2])

    def _segment_free(self, grid: Field, a: np.ndarray, b: np.ndarray) -> bool:
        n = max(int(math.ceil(np.linalg.norm(b - a) / (0.33 * grid.res))), 1)
        t = np.linspace(0.0, 1.0, n + 1)[:, None]
        if isinstance(grid, LazyRiskField):  # (in order, stopping at the first blocked sample: the same answer)
            return grid.all_free(a + t * (b - a))
        return bool(np.all(grid.sample(a + t * (b - a)) >= self.h_free))

    def _string_pull(self, grid: Field, pts: np.ndarray) -> np.ndarray:
        """Keep the longest straight segments that stay free (greedy, from the start)."""
        out = [pts[0]]
        i, n = 0, len(pts)
        while i < n - 1:
            j = i + 1
            # grow the segment while it stays free (doubling, then back off linearly)
            step = 1
            best = j
            while j < n and self._segment_free(grid, pts[i], pts[j]):
                best = j
                step *= 2
                j = min(i + step, n - 1) if j < n - 1 else n
            j = best + 1
            while j < n and self._segment_free(grid, pts[i], pts[j]):
                best = j
                j += 1
            out.append(pts[best])
            i = best
        return np.array(out)

    def _smooth(self, grid: Field, poly: np.ndarray) -> np.ndarray:
        """Resample every ds and round the corners (moving average over smooth_m), keeping
        the rounded samples only where they stay free; ends fixed."""
        pts = resample(poly, self.opt.ds)
        if len(pts) < 5:
            return pts
        w = max(int(self.opt.smooth_m / self.opt.ds), 1)
        sm = pts.copy()
        for _ in range(2):
            padded = np.concatenate([np.repeat(sm[:1], w, axis=0), sm, np.repeat(sm[-1:], w, axis=0)])
            kern = np.ones(2 * w + 1) / (2 * w + 1)
            sm = np.stack([np.convolve(padded[:, d], kern, mode="valid") for d in range(3)], axis=1)
            sm[0], sm[-1] = pts[0], pts[-1]
        ok = grid.sample(sm) >= self.h_free
        if not ok.all():
            # fall back to the straight polyline around failing samples (blend over w samples)
            wgt = ndimage.uniform_filter1d((~ok).astype(float), size=2 * w + 1)
            wgt = np.clip(3.0 * wgt, 0.0, 1.0)[:, None]
            sm = wgt * pts + (1.0 - wgt) * sm
        return resample(sm, self.opt.ds)
