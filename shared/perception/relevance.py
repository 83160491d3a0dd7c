"""Which splats decide safety ahead of the robot, and how much a belief's views paid on them.

docs/design/perception.md ("Safety-decisive uncertainty") derives it. In short, on route points p_k
(every `spacing` along the route, from `skip` on) with speed v_k:

- the stopping envelope d_k = v_k^2 / (2 a_max) + track_margin: the safety row alpha_s(h) = sqrt(2 a_max h)
  binds once h_s <= v^2 / (2 a_max), and the executed path strays from the route by up to track_margin;
- splat i is *decisive* at p_k when its AV@R term comes within the envelope: rho_i(p_k) <= d_k;
- its weight is how much its uncertainty moves h_s there, from the soft-min weights w_ik = softmax(-beta rho)_i:
      |d h_s(p_k) / d pos_var_i| = w_ik c_eps / (2 s_ik),   s_ik = sqrt(u^T Sigma_i u + pos_var_i);
- the payoff of a final belief (pos_var) is the first-order share of that h_s gain it delivered:
      R = sum_(k,i decisive) g_ik (pv0_i - pv_i) / sum g_ik pv0_i   in [0, 1] while pv <= pv0;
- the payoff *ahead* scores each route point's terms on the belief the robot had when it got there (the last
  view taken at or before the tick it came within the envelope d_k of p_k): a view of a splat after the robot
  has passed the points it decided did not make those points safer (issue 34's finding 2):
      R_ahead = sum_(k,i) g_ik (pv0_i - pv_i(t_k)) / sum g_ik pv0_i,   t_k = arrival at p_k.

The weights are computed once, on the prior belief and one route (the planned route from the start): the same
set and weights score every row of a comparison.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from shared.safety.risk import avar_coeff, splat_risk

DEFAULT_SPACING_M = 0.1  # route points this far apart [m]
DEFAULT_SKIP_M = 0.5  # the route's first 0.5 m: reached before a second view (2 Hz at 0.5 m/s) can change it
DEFAULT_TRACK_MARGIN_M = 0.2  # how far the executed path strays from the planned one [m]


@dataclass(frozen=True)
class DecisiveSet:
    ids: np.ndarray  # [M] splat indices (each once)
    weight: np.ndarray  # [M] sum over route points of |d h_s / d pos_var_i| [1/m]
    pos_var0: np.ndarray  # [M] the prior pos_var of those splats [m^2]
    n_points: int  # route points scored
    n_binding_points: int  # route points with at least one decisive splat
    points: np.ndarray  # [K, 3] the route points scored
    envelope: np.ndarray  # [K] their stopping envelopes d_k [m]
    pair_point: np.ndarray  # [P] the route point k of each decisive (point, splat) pair
    pair_splat: np.ndarray  # [P] the splat of each pair, as an index into `ids`
    pair_weight: np.ndarray  # [P] g_ik [1/m]; summed per splat it is `weight`

    @property
    def h_gain_available_m(self) -> float:
        """sum g pv0: the first-order h_s gain (summed over route points) of a certain map [m]."""
        return float(self.weight @ self.pos_var0)

    def payoff(self, pos_var: np.ndarray) -> float:
        """R: the share of the available first-order h_s gain that a belief with `pos_var` [N] delivered."""
        total = self.h_gain_available_m
        if total <= 0:
            return 0.0
        pv = np.asarray(pos_var, dtype=np.float64)[self.ids]
        return float(self.weight @ (self.pos_var0 - pv) / total)

    def payoff_ahead(self, view_ticks: np.ndarray, pos_var_views: np.ndarray, arrival: np.ndarray) -> float:
        """R_ahead: the share of the available h_s gain delivered before the robot got to each point.

        view_ticks [V] (non-decreasing): the tick of each view; pos_var_views [V, M]: the pos_var of `ids` after
        that view; arrival [K]: the tick at which the robot got to each route point (`arrival_ticks`). A point's
        terms use the last view at or before its arrival (none: the prior, no gain)."""
        total = self.h_gain_available_m
        ticks = np.asarray(view_ticks, dtype=np.float64).reshape(-1)
        pvv = np.asarray(pos_var_views, dtype=np.float64)
        arr = np.asarray(arrival, dtype=np.float64).reshape(-1)
        if pvv.shape != (len(ticks), len(self.ids)) or arr.shape != (self.n_points,):
            raise ValueError(f"pos_var_views, arrival: expected [{len(ticks)}, {len(self.ids)}] and "
                             f"[{self.n_points}], got {list(pvv.shape)} and {list(arr.shape)}")
        if np.any(np.diff(ticks) < 0):
            raise ValueError("view_ticks: expected non-decreasing ticks")
        if total <= 0 or len(self.pair_point) == 0 or len(ticks) == 0:  # no view: the prior everywhere
            return 0.0
        v = np.searchsorted(ticks, arr[self.pair_point], side="right") - 1  # the last view at or before
        pv0 = self.pos_var0[self.pair_splat]
        pv = np.where(v >= 0, pvv[np.maximum(v, 0), self.pair_splat], pv0)
        return float(self.pair_weight @ (pv0 - pv) / total)


def arrival_ticks(path: np.ndarray, points: np.ndarray, envelope: np.ndarray) -> np.ndarray:
    """[K] the first tick at which `path` [T, 3] (one position per tick) comes within envelope[k] of points[k];
    a point it never comes that close to: the tick of its closest approach."""
    P = np.asarray(path, dtype=np.float64).reshape(-1, 3)
    Q = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    env = np.asarray(envelope, dtype=np.float64).reshape(-1)
    if len(P) == 0 or env.shape != (len(Q),):
        raise ValueError(f"path, envelope: expected a non-empty path and {len(Q)} envelopes, got {len(P)} "
                         f"positions and {env.shape[0]}")
    d = np.linalg.norm(P[None, :, :] - Q[:, None, :], axis=2)  # [K, T]
    inside = d <= env[:, None]
    first: np.ndarray = np.where(inside.any(axis=1), np.argmax(inside, axis=1), np.argmin(d, axis=1))
    return first.astype(np.int64)


def route_samples(points: np.ndarray, speed: np.ndarray | None = None, spacing: float = DEFAULT_SPACING_M,
                  skip: float = DEFAULT_SKIP_M) -> tuple[np.ndarray, np.ndarray]:
    """(points [K, 3], speed [K]) every `spacing` along the polyline `points` [P, 3], from arc length `skip`.
    `speed` [P] is interpolated (None: zeros, the envelope is the track margin alone)."""
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if not spacing > 0 or skip < 0:
        raise ValueError(f"spacing, skip: expected spacing > 0 and skip >= 0, got {spacing}, {skip}")
    v = np.zeros(len(P)) if speed is None else np.asarray(speed, dtype=np.float64).reshape(-1)
    if v.shape != (len(P),):
        raise ValueError(f"speed: expected {len(P)} values, got {v.shape[0]}")
    if len(P) == 0:
        return np.empty((0, 3)), np.empty(0)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))])
    q = np.arange(skip, s[-1] + 1e-12, spacing)
    out = np.stack([np.interp(q, s, P[:, a]) for a in range(3)], axis=1)
    return out, np.interp(q, s, v)


def decisive_set(means: np.ndarray, covs: np.ndarray, pos_var: np.ndarray, route: np.ndarray,
                 speed: np.ndarray, *, eps: float, beta: float, r_v: float, a_max: float,
                 track_margin: float = DEFAULT_TRACK_MARGIN_M) -> DecisiveSet:
    """The decisive splats of `route` [K, 3] (speeds [K]) on the belief (means [N, 3], covs [N, 3, 3],
    pos_var [N]) and their weights (module docstring)."""
    mu = np.asarray(means, dtype=np.float64)
    pv = np.asarray(pos_var, dtype=np.float64)
    R = np.asarray(route, dtype=np.float64).reshape(-1, 3)
    v = np.asarray(speed, dtype=np.float64).reshape(-1)
    if v.shape != (len(R),) or pv.shape != (len(mu),) or not np.isfinite(v).all() or not np.isfinite(pv).all():
        raise ValueError("speed, pos_var: expected one finite value per route point / splat")
    if not (a_max > 0 and beta > 0 and track_margin >= 0):
        raise ValueError(f"a_max, beta, track_margin: expected positive (margin >= 0), got {a_max}, {beta}, "
                         f"{track_margin}")
    c = avar_coeff(eps)
    env = v ** 2 / (2 * a_max) + track_margin  # [K]
    # any splat with rho < d + 40 / beta (weight ratio e^-40 to the binding ones) lies within this reach
    s_max = np.sqrt(np.linalg.eigvalsh(covs)[:, -1] + pv) if len(mu) else np.zeros(0)
    reach = float(env.max(initial=0.0)) + 40.0 / beta + c * float(s_max.max(initial=0.0)) + r_v
    acc = np.zeros(len(mu))
    n_bind = 0
    pairs: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (point k, splat, g_ik) per binding point
    tree = cKDTree(mu) if len(mu) else None
    for k, p in enumerate(R):
        ids = np.asarray(tree.query_ball_point(p, reach), dtype=np.int64) if tree is not None else np.zeros(0, int)
        if len(ids) == 0:
            continue
        rho = splat_risk(p, mu[ids], covs[ids], pv[ids], eps, r_v, derivatives=False)
        e = np.exp(-beta * (rho - rho.min()))
        w = e / e.sum()
        bind = rho <= env[k]
        if not bind.any():
            continue
        n_bind += 1
        d = mu[ids] - p
        q = np.einsum("ni,nij,nj->n", d, covs[ids], d) / np.einsum("ni,ni->n", d, d)
        s = np.sqrt(q + pv[ids])
        g = w[bind] * c / (2 * s[bind])
        np.add.at(acc, ids[bind], g)
        pairs.append((np.full(int(bind.sum()), k, dtype=np.int64), ids[bind], g))
    sel = np.flatnonzero(acc > 0)
    pk, pi, pg = (np.concatenate(a) for a in zip(*pairs)) if pairs else (np.zeros(0, np.int64),) * 2 + (np.zeros(0),)
    keep = pg > 0  # (a weight that underflowed to 0 is no pair: its splat may not be in `sel`)
    return DecisiveSet(ids=sel, weight=acc[sel], pos_var0=pv[sel].copy(), n_points=len(R), n_binding_points=n_bind,
                       points=R.copy(), envelope=env, pair_point=pk[keep], pair_splat=np.searchsorted(sel, pi[keep]),
                       pair_weight=pg[keep])
