"""certified_samples' loop in one numba call (shared.safety.segment_kernels, SafetyBarrier.segment_rounds,
`grid=True`) against the Python loop it replaces, on two barriers over the same map (their warm
starts evolve alike): the same samples bitwise, the same evaluations, certificate, bound and G;
through the level table's growth, the scratch buffers' growth and the sample budget; and the
filter's decisions along closed loops near walls, bitwise the same. On the code before it
(no `grid`), these fail with a TypeError.
"""

import math

import numpy as np
import pytest

from benchmarks.barrier_room import room_map, states_near
from shared.params import Params
from shared.safety.backup_segment import certified_samples
from shared.safety.barrier import SafetyBarrier
from shared.safety.cbf import BACKUP_DS, BACKUP_MAX_SAMPLES, BACKUP_SKIP, BACKUP_SLACK, BACKUP_TOL
from shared.safety.dynamics import DoubleIntegrator3D
from shared.safety.filter import SafetyFilter
from shared.safety.lipschitz import lipschitz_of
from shared.safety.nominal import pd_double_integrator
from tests.builders import Without

EPS, BETA, R_V, MARGIN = 0.75, 50.0, 0.15, 0.01


@pytest.fixture(scope="module")
def room():
    m = room_map(30_000, seed=5)
    return m, SafetyBarrier(m, EPS, BETA, R_V), SafetyBarrier(m, EPS, BETA, R_V)


def _same(a, b):
    assert np.array_equal(a.fs, b.fs) and np.array_equal(a.hs, b.hs)
    assert (a.n_eval, a.certified) == (b.n_eval, b.certified)
    assert a.lower_bound == b.lower_bound or (math.isnan(a.lower_bound) and math.isnan(b.lower_bound))
    assert a.lip == b.lip or (math.isnan(a.lip) and math.isnan(b.lip))


def _cases(m, k, seed):
    rng = np.random.default_rng(seed)
    a = np.vstack([states_near(m, k - k // 3, seed=seed, d_lo=0.01, d_hi=0.3),
                   states_near(m, k // 3, seed=seed + 1, d_lo=0.02, d_hi=0.1, surfaces_only=False)])
    u = rng.normal(size=a.shape)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return [(a[i], u[i], float(rng.uniform(0.05, 1.2))) for i in range(len(a))]


@pytest.mark.parametrize("max_samples", [BACKUP_MAX_SAMPLES, 6])
def test_the_same_samples_as_the_python_loop(room, max_samples):
    m, fast, twin = room
    slow = Without(twin, "segment_rounds")
    lip_f, lip_s = lipschitz_of(fast), lipschitz_of(twin)
    n_cert = n_budget = 0
    for margin in (MARGIN, 0.3):  # 0.3: the targets sit far below the margin + skip (deeper levels)
        for p, vhat, d in _cases(m, 24, seed=11):
            h0, h1 = (float(h) for h in fast.h_many(np.stack([p, p + d * vhat])))
            twin.h_many(np.stack([p, p + d * vhat]))
            args = (d, h0, h1, margin)
            rest = (BACKUP_TOL, BACKUP_SKIP, BACKUP_DS, max_samples, BACKUP_SLACK)
            new = certified_samples(fast, p, vhat, *args, lip_f, *rest, grid=True)
            old = certified_samples(slow, p, vhat, *args, lip_s, *rest)
            _same(new, old)
            n_cert += new.certified
            n_budget += not new.certified
    if max_samples == 6:
        assert n_budget > 3  # the budget path (the fallback bound) is taken
    else:
        assert n_cert > 5


def test_level_table_and_scratch_growth(room):
    m, _, _ = room
    fast, twin = SafetyBarrier(m, EPS, BETA, R_V), SafetyBarrier(m, EPS, BETA, R_V)
    slow = Without(twin, "segment_rounds")
    grown = 0
    for p, vhat, d in _cases(m, 6, seed=4):
        h0, h1 = (float(h) for h in fast.h_many(np.stack([p, p + d * vhat])))
        twin.h_many(np.stack([p, p + d * vhat]))
        for b in (fast, twin):  # scratch buffers too small for a sample: the kernel hands back, Python grows them
            sc = b._sample_scratch  # the samples' own (SafetyBarrier.sample_h_many)
            sc.idx, sc.rho, sc.ew = np.empty(8, np.int64), np.empty(8), np.empty(8)
        rest = (BACKUP_TOL, BACKUP_SKIP, BACKUP_DS, BACKUP_MAX_SAMPLES, BACKUP_SLACK)
        # a margin far below the surface: targets below the level table's first size (it grows)
        new = certified_samples(fast, p, vhat, d, h0, h1, -3.0, lipschitz_of(fast), *rest, grid=True)
        old = certified_samples(slow, p, vhat, d, h0, h1, -3.0, lipschitz_of(twin), *rest)
        _same(new, old)
        grown += len(fast._sample_scratch.idx) > 8
    assert grown == 6


def test_filter_decisions_unchanged_along_closed_loops(room):
    m, _, _ = room
    prm = Params()
    model = DoubleIntegrator3D()
    fast, twin = SafetyBarrier(m, EPS, BETA, R_V), SafetyBarrier(m, EPS, BETA, R_V)
    pts = states_near(m, 6, seed=8, d_lo=0.05, d_hi=0.4)
    n_samples = 0
    for a, b in zip(pts[:3], pts[3:], strict=True):
        f_new, f_old = SafetyFilter(model, fast, prm), SafetyFilter(model, Without(twin, "segment_rounds"), prm)
        x = model.state_from(a)
        for _ in range(60):
            u_ref = pd_double_integrator(x, b, prm)
            r_new, r_old = f_new.step(x, u_ref), f_old.step(x, u_ref)
            assert np.array_equal(r_new.u, r_old.u) and r_new.status == r_old.status
            for k in ("safety_mode", "backup_samples", "shielded", "shield_checks", "backup_rows"):
                assert r_new.info[k] == r_old.info[k], k
            h_n, h_o = r_new.info["h_bk"], r_old.info["h_bk"]
            assert h_n == h_o or (math.isnan(h_n) and math.isnan(h_o))
            n_samples += r_new.info["backup_samples"]
            x = model.step(x, r_new.u, 1.0 / prm.control_hz)
    assert n_samples > 50
