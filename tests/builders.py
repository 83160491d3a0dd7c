"""Synthetic maps the tests build (shared by several test files; no test imports another).

    random_map(n, seed)  n random anisotropic splats in a cube, with an extra position variance
    wall_map(n, seed)    thin splats on two perpendicular walls and a floor, like a trained surface
    corner_run(form)     the double integrator slid into the concave corner of wall_map (closed loop)
    Without(barrier, *names)  the barrier with some of its methods hidden: the path a barrier without them takes
    room_walks(m, ...)   short walks from points near the walls and inside the floater clouds of a room map
"""

from __future__ import annotations

from functools import cache
from typing import Any

import numpy as np

from benchmarks.barrier_room import states_near
from shared.maps.splatmap import SplatMap
from shared.params import Params
from shared.safety.barrier import BruteForceBarrier, SafetyBarrier
from shared.safety.dynamics import DoubleIntegrator3D, nominal_input
from shared.safety.filter import SafetyFilter


def random_map(n: int, seed: int, spread: float = 2.0, pos_var: bool = True) -> SplatMap:
    rng = np.random.default_rng(seed)
    return SplatMap.from_activated(
        rng.uniform(-spread, spread, (n, 3)), rng.normal(size=(n, 4)),
        np.exp(rng.uniform(-4.5, -1.5, (n, 3))), rng.uniform(0.1, 1.0, n), rng.uniform(0, 1, (n, 3)),
        pos_var=rng.uniform(0, 2e-3, n) if pos_var else None)


def wall_map(n: int, seed: int) -> SplatMap:
    """Thin splats on two perpendicular walls (x = 0, y = 1.5) and a floor (z = 0)."""
    rng = np.random.default_rng(seed)
    k = n // 3
    a = np.stack([np.zeros(k), rng.uniform(-3, 3, k), rng.uniform(0, 2, k)], 1)
    b = np.stack([rng.uniform(0, 3, k), np.full(k, 1.5), rng.uniform(0, 2, k)], 1)
    c = np.stack([rng.uniform(-3, 3, n - 2 * k), rng.uniform(-3, 3, n - 2 * k), np.zeros(n - 2 * k)], 1)
    means = np.vstack([a, b, c])
    # thin axis along the wall normal: x for wall a, y for wall b, z for the floor
    scales = np.vstack([np.tile([0.004, 0.03, 0.03], (k, 1)), np.tile([0.03, 0.004, 0.03], (k, 1)),
                        np.tile([0.03, 0.03, 0.004], (n - 2 * k, 1))]) * rng.uniform(0.7, 1.3, (n, 1))
    return SplatMap.from_activated(means, np.tile([1.0, 0, 0, 0], (n, 1)), scales, np.full(n, 0.9),
                                   np.full((n, 3), 0.5))


@cache
def corner_run(form: str, margin: float | None = None) -> tuple[float, float]:
    """Slide along wall x = 0 into the concave corner with wall y = 1.5 at up to 1 m/s (50 Hz);
    the goal lies behind the walls. Two runs from cold filters; returns (min h_s by brute force
    over every step, mean final y). `margin` is h_margin (None: the Params default). Cached:
    the runs are deterministic, and several tests compare the same forms."""
    sm = wall_map(6000, 21)
    kw: dict[str, Any] = {} if margin is None else {"h_margin": margin}
    prm = Params(safety_form=form, v_max=1.0, kp=5.0, kd=1.0, **kw)
    fast = SafetyBarrier(sm, prm.eps, prm.beta, prm.r_v)
    bf = BruteForceBarrier(sm, prm.eps, prm.beta, prm.r_v)
    model = DoubleIntegrator3D()
    rng = np.random.default_rng(1)
    worst, ys = np.inf, []
    for _ in range(2):
        start = np.array([rng.uniform(0.3, 0.6), rng.uniform(-2.5, -1.0), rng.uniform(0.6, 1.4)])
        goal = np.array([rng.uniform(-1.5, -0.5), rng.uniform(2.0, 3.0), start[2]])
        x = model.state_from(start)
        filt = SafetyFilter(model, fast, prm)
        for _ in range(300):
            x = model.step(x, filt.step(x, nominal_input(model, x, goal, prm)).u, 0.02)
            worst = min(worst, bf.h(x[:3]))
        ys.append(x[1])
    return float(worst), float(np.mean(ys))


class Without:
    """`barrier` with the methods `names` hidden (getattr raises AttributeError, as on a barrier that has
    none): e.g. Without(b, "segment_rounds") takes certified_samples' Python loop, Without(b, "segment_rounds",
    "segment_curvature") its loop with the gradient bound alone. Everything else is the barrier's own."""

    def __init__(self, barrier: Any, *names: str) -> None:
        self._barrier, self._hidden = barrier, frozenset(names)

    def __getattr__(self, name: str) -> Any:
        if name in self._hidden:
            raise AttributeError(f"{type(self._barrier).__name__}.{name} is hidden here")
        return getattr(self._barrier, name)


def room_walks(m: SplatMap, n_wall: int, n_floater: int, seed: int, walk_seed: int, steps: int,
               d_hi: float) -> np.ndarray:
    """[(n_wall + n_floater) steps, 3]: points 2 cm-d_hi from the opaque splats (states_near, seed) and 2-10 cm
    inside floater clouds (seed + 1), each the start of a walk of `steps` points 1 cm apart in a random
    direction (walk_seed): the warm start and the trajectory cache in use, and the cold cut at each jump."""
    rng = np.random.default_rng(walk_seed)
    near = np.vstack([states_near(m, n_wall, seed=seed, d_lo=0.02, d_hi=d_hi),
                      states_near(m, n_floater, seed=seed + 1, d_lo=0.02, d_hi=0.1, surfaces_only=False)])
    out = []
    for a in near:
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        out.extend(a + 0.01 * k * u for k in range(steps))
    return np.array(out)
