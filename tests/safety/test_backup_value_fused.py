"""The shield's h_bk at x+ in one numba call (SafetyBarrier.segment_low, segment_kernels._segment_low) against
backup_value's calls one after the other (sample_h_many at the ends, the early test, certified_samples), on two
barriers over the same map (their warm starts and caches evolve alike): the same value, bitwise, and the same
warm start after it; through the early test, the certified rounds, the sample budget's fallback bound and the
scratch buffers' growth; and the filter's decisions along closed loops near walls. On the code before it (no
segment_low) the fused side takes the same path as the other, and the path counts below fail.
"""

import numpy as np
import pytest

import shared.safety.backup_shield as backup_shield
from benchmarks.barrier_room import room_map, states_near
from shared.params import Params
from shared.safety.barrier import SafetyBarrier
from shared.safety.dynamics import DoubleIntegrator3D
from shared.safety.filter import SafetyFilter
from shared.safety.nominal import pd_double_integrator

EPS, BETA, R_V = 0.75, 50.0, 0.15


class Sequential(SafetyBarrier):
    """The barrier without segment_low: backup_value takes its calls one after the other."""
    segment_low = None


class Counted(SafetyBarrier):
    """The barrier with segment_low, counting how each call ended."""

    def __init__(self, *args):
        super().__init__(*args)
        self.paths = {"early": 0, "certified": 0, "fallback": 0}

    def segment_low(self, *args):
        out = super().segment_low(*args)
        certified, _, fs, *_ = out
        self.paths["early" if len(fs) == 2 else "certified" if certified else "fallback"] += 1
        return out


@pytest.fixture(scope="module")
def room():
    return room_map(30_000, seed=5)


def _states(m, k, seed):
    """Double-integrator states near walls, some inside floater clouds and some in the open (the early test),
    speeds 0.05-2 m/s in random directions."""
    rng = np.random.default_rng(seed)
    p = np.vstack([states_near(m, k - 2 * (k // 3), seed=seed, d_lo=0.0, d_hi=0.4),
                   states_near(m, k // 3, seed=seed + 1, d_lo=0.02, d_hi=0.1, surfaces_only=False),
                   states_near(m, k // 3, seed=seed + 2, d_lo=0.5, d_hi=1.2)])
    v = rng.normal(size=p.shape)
    v *= rng.uniform(0.05, 2.0, size=(len(p), 1)) / np.linalg.norm(v, axis=1, keepdims=True)
    return np.hstack([p, v])


def _same_values(fused, sequential, states, prm):
    model = DoubleIntegrator3D()
    for x in states:
        new = backup_shield.backup_value(model, x, fused, prm)
        old = backup_shield.backup_value(model, x, sequential, prm)
        assert new == old or (np.isnan(new) and np.isnan(old)), (x, new, old)
        assert np.array_equal(fused._sample_hint, sequential._sample_hint)


def test_the_same_value_as_the_calls_in_turn(room):
    fused, sequential = Counted(room, EPS, BETA, R_V), Sequential(room, EPS, BETA, R_V)
    _same_values(fused, sequential, _states(room, 90, seed=3), Params())
    assert fused.paths["early"] >= 5 and fused.paths["certified"] >= 20, fused.paths


def test_the_budget_fallback_and_the_scratch_growth(room, monkeypatch):
    monkeypatch.setattr(backup_shield, "BACKUP_MAX_SAMPLES", 3)  # both sides: the budget runs out
    fused, sequential = Counted(room, EPS, BETA, R_V), Sequential(room, EPS, BETA, R_V)
    for b in (fused, sequential):  # too small for one sample: the kernel hands back at the ends, Python grows them
        sc = b._sample_scratch
        sc.idx, sc.rho, sc.ew = np.empty(8, np.int64), np.empty(8), np.empty(8)
    _same_values(fused, sequential, _states(room, 60, seed=9), Params())
    assert len(fused._sample_scratch.idx) > 8
    assert fused.paths["fallback"] >= 5, fused.paths


def test_filter_decisions_unchanged_along_closed_loops(room):
    prm = Params()
    model = DoubleIntegrator3D()
    fused, sequential = Counted(room, EPS, BETA, R_V), Sequential(room, EPS, BETA, R_V)
    pts = states_near(room, 8, seed=8, d_lo=0.05, d_hi=0.4)
    checks = 0
    for a, b in zip(pts[:4], pts[4:], strict=True):
        f_new, f_old = SafetyFilter(model, fused, prm), SafetyFilter(model, sequential, prm)
        x = model.state_from(a)
        for _ in range(80):
            u_ref = pd_double_integrator(x, b, prm)
            r_new, r_old = f_new.step(x, u_ref), f_old.step(x, u_ref)
            assert np.array_equal(r_new.u, r_old.u) and r_new.status == r_old.status
            for k in ("safety_mode", "backup_samples", "shielded", "shield_checks", "backup_rows", "h_bk"):
                assert r_new.info[k] == r_old.info[k], k
            checks += r_new.info["shield_checks"]
            x = model.step(x, r_new.u, 1.0 / prm.control_hz)
    assert checks > 40 and sum(fused.paths.values()) == checks
