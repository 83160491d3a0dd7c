"""The shield's values at x+ from the barrier's loose samples (issue 31, shared.safety.backup_shield):
h_E = sample_h_many at the segment's ends too, and only the lower values h_E - err certify.

- against the dense reference (h_s to 1e-12 every 1 mm of x+'s stopping segment), on states near
  the walls and inside the floater clouds of benchmarks.barrier_room, at speed, with inputs from the
  box: where the shield keeps the input the dense h_bk(x+) is >= min(h_bk, 0) - BACKUP_TOL (the
  shield never accepts where the dense values say it must brake), and backup_value(x+) is never
  above the dense values at the segment's two ends (it is a lower value there);
- the shield's values leave evaluate's warm start and trajectory cache alone (on the code before,
  backup_value called h_many at the ends, which moved evaluate's warm start: this part fails there).
"""

import math

import numpy as np
import pytest

from benchmarks.barrier_room import room_map, states_near
from shared.params import Params
from shared.safety.backup_shield import backup_value, shield
from shared.safety.barrier import SafetyBarrier
from shared.safety.cbf import BACKUP_TOL, safety_terms, stopping_distance
from shared.safety.dynamics import DoubleIntegrator3D

EPS, BETA, R_V = 0.75, 50.0, 0.15
PRM = Params()
MODEL = DoubleIntegrator3D()
DT = 1.0 / PRM.control_hz


@pytest.fixture(scope="module")
def room():
    return room_map(30_000, seed=9)


def _dense(ref: SafetyBarrier, x: np.ndarray) -> tuple[float, float, float]:
    """(min of h_s on x's stopping segment every 1 mm, h_s at its start, at its end) to 1e-12."""
    a = min(PRM.a_max, PRM.u_max_accel)
    p, v = MODEL.position(x), MODEL.position_velocity(x)
    s = float(np.linalg.norm(v))
    d = stopping_distance(s, a)
    f = np.linspace(0.0, 1.0, max(int(math.ceil(d / 0.001)), 1) + 1)
    h = ref.h_many(p + np.outer(f * d, v / s if s > 0.0 else np.zeros(3)))
    pad = 1e-12 * max(abs(float(h.min())), 1e-3)  # the reference's own error
    return float(h.min()) - pad, float(h[0]) + pad, float(h[-1]) + pad


def test_the_shield_never_accepts_where_the_dense_values_say_brake(room):
    fast = SafetyBarrier(room, EPS, BETA, R_V)
    ref = SafetyBarrier(room, EPS, BETA, R_V, tol=1e-12)
    rng = np.random.default_rng(31)
    lo, hi = MODEL.u_bounds(PRM)
    starts = np.vstack([states_near(room, 16, seed=41, d_lo=0.02, d_hi=0.35),
                        states_near(room, 8, seed=42, d_lo=0.02, d_hi=0.15, surfaces_only=False)])
    kept = braked = 0
    for p in starts:
        for _ in range(3):
            v = rng.normal(size=3)
            x = np.concatenate([p, v / np.linalg.norm(v) * rng.uniform(0.3, 2.5)])
            terms = safety_terms(MODEL, x, fast, PRM)
            u = rng.uniform(lo, hi)
            x_next = MODEL.step(x, u, DT)
            dense_min, dense_p, dense_e = _dense(ref, x_next)
            value = backup_value(MODEL, x_next, fast, PRM)
            # a lower value: never above h_s at the two ends of the segment it sampled
            assert value + PRM.h_margin <= min(dense_p, dense_e), (x_next, value, dense_p, dense_e)
            out, replaced, checks = shield(MODEL, x, u, terms.h_bk, terms.h_cert, fast, PRM, DT)
            if replaced:
                braked += 1
                continue
            kept += checks
            if math.isfinite(terms.h_bk):
                floor = min(terms.h_bk, 0.0) - BACKUP_TOL
                assert dense_min - PRM.h_margin >= floor, (x, u, terms.h_bk, value, dense_min)
    assert kept >= 10 and braked >= 3, (kept, braked)  # both sides of the check were met


def test_the_shield_leaves_evaluate_alone(room):
    fast = SafetyBarrier(room, EPS, BETA, R_V)
    rng = np.random.default_rng(7)
    for p in states_near(room, 6, seed=43, d_lo=0.05, d_hi=0.3):
        v = rng.normal(size=3)
        x = np.concatenate([p, 1.5 * v / np.linalg.norm(v)])
        assert math.isfinite(backup_value(MODEL, x, fast, PRM))
    # the samples' own warm start and cache: evaluate's are untouched (old code: h_many moved _hint)
    assert fast.warm_start is None and fast.cache_stats == (0, 0)
