"""h_s at the robot at the tolerance its row needs (shared.safety.cbf.robot_value, issue 31): the default
"backup" form of a relative-degree-2 model reads it at the samples' tolerance (SafetyBarrier.robot_evaluate),
every other row at evaluate's 1e-9. On the surrounded room of benchmarks.barrier_room:

- the loose value brackets the float64 brute force, h - error_bound <= h_s <= h, with the gradient and
  Hessian within their bounds, along walks near walls and inside floater clouds; it is loose (further
  than 1e-9 somewhere) and sums fewer splats than evaluate;
- every other form, a relative-degree-1 model and a barrier without loose samples get evaluate's, bitwise;
- robot_evaluate keeps its own warm start: evaluate's and the samples' are left as they were;
- the backup row's certificate takes the lower value at the robot: with a robot value whose error bound
  is large (honest: h + E with error_bound E), the certified bound stays below the dense minimum of h_s on
  the stopping segment (it fails without either `- bv.error_bound` of backup_row: in the skip test, and
  in the robot's value handed to certified_samples).
"""

import numpy as np
import pytest

from benchmarks.barrier_room import room_map, states_near
from shared.params import Params
from shared.safety.backup_segment import SAMPLE_FLOOR, SAMPLE_TOL
from shared.safety.barrier import BarrierValue, BruteForceBarrier, SafetyBarrier
from shared.safety.cbf import robot_value, safety_terms, stopping_distance
from shared.safety.dynamics import DoubleIntegrator3D, Unicycle
from tests.builders import room_walks

EPS, BETA, R_V = 0.75, 50.0, 0.15


@pytest.fixture(scope="module")
def room():
    m = room_map(30_000, seed=5)
    return m, BruteForceBarrier(m, EPS, BETA, R_V)


def _walks(m) -> np.ndarray:
    """Points 2-30 cm from walls and 2-10 cm inside floater clouds, each the start of a 1 cm-step walk."""
    return room_walks(m, 10, 6, seed=31, walk_seed=8, steps=5, d_hi=0.3)


def test_the_backup_forms_robot_value_brackets_the_brute_force(room):
    m, bf = room
    fast = SafetyBarrier(m, EPS, BETA, R_V)
    model, prm = DoubleIntegrator3D(), Params()
    assert prm.safety_form == "backup"
    gap, n_loose, n_exact = 0.0, [], []
    for p in _walks(m):
        val = robot_value(model, model.state_from(p), fast, prm)
        ref = bf.evaluate(p)
        assert val.error_bound > 0.0
        assert val.h - val.error_bound - 1e-12 <= ref.h <= val.h + 1e-12, (p, val.h, val.error_bound, ref.h)
        assert float(np.linalg.norm(val.grad - ref.grad)) <= val.grad_error_bound + 1e-9
        assert float(np.linalg.norm(val.hess - ref.hess, 2)) <= val.hess_error_bound + 1e-7
        gap = max(gap, (val.h - ref.h) / max(abs(ref.h), 1e-3))
        n_loose.append(val.n_evaluated)
        n_exact.append(SafetyBarrier.from_index(fast.index, EPS, BETA, R_V).evaluate(p).n_evaluated)
    assert gap > 1e-8, gap  # the samples' tolerance, not evaluate's 1e-9
    assert np.median(n_loose) < np.median(n_exact), (np.median(n_loose), np.median(n_exact))


@pytest.mark.parametrize("form", ["hocbf", "hocbf_printed", "braking"])
def test_every_other_row_reads_evaluate(room, form):
    m, _ = room
    a, b = SafetyBarrier(m, EPS, BETA, R_V), SafetyBarrier(m, EPS, BETA, R_V)
    model, prm = DoubleIntegrator3D(), Params(safety_form=form)
    for p in _walks(m)[:20]:
        got, want = robot_value(model, model.state_from(p), a, prm), b.evaluate(p)
        assert (got.h, got.error_bound, got.n_evaluated) == (want.h, want.error_bound, want.n_evaluated)
        np.testing.assert_array_equal(got.grad, want.grad)
        np.testing.assert_array_equal(got.hess, want.hess)


def test_a_first_order_model_and_a_plain_barrier_read_evaluate(room):
    m, bf = room
    a, b = SafetyBarrier(m, EPS, BETA, R_V), SafetyBarrier(m, EPS, BETA, R_V)
    di, prm = DoubleIntegrator3D(), Params()
    for p in _walks(m)[:10]:
        uni = Unicycle(height=float(p[2]))
        x = np.array([p[0], p[1], 0.3])
        got, want = robot_value(uni, x, a, prm), b.evaluate(uni.position(x))
        assert (got.h, got.error_bound, got.n_evaluated) == (want.h, want.error_bound, want.n_evaluated)
        # BruteForceBarrier has no loose samples: evaluate's, exact (err 0)
        plain = robot_value(di, di.state_from(p), bf, prm)
        assert plain.h == bf.evaluate(p).h and plain.error_bound == 0.0


def test_robot_evaluate_leaves_evaluates_and_the_samples_state_alone(room):
    m, _ = room
    a = SafetyBarrier(m, EPS, BETA, R_V)
    b = SafetyBarrier.from_index(a.index, EPS, BETA, R_V)
    tol, floor, _ = a.sample_tolerance(SAMPLE_TOL, SAMPLE_FLOOR)
    pts = _walks(m)
    for k, p in enumerate(pts):
        a.robot_evaluate(p + 0.05, tol, floor)  # b never makes it
        va, vb = a.evaluate(p), b.evaluate(p)
        assert (va.h, va.n_evaluated, va.error_bound) == (vb.h, vb.n_evaluated, vb.error_bound), k
        np.testing.assert_array_equal(va.grad, vb.grad)
        q = pts[(k + 3) % len(pts)][None, :]
        assert np.array_equal(a.sample_h_many(q, tol, floor), b.sample_h_many(q, tol, floor)), k
    np.testing.assert_array_equal(a._hint, b._hint)
    np.testing.assert_array_equal(a._sample_hint, b._sample_hint)


class _LooseAtTheRobot(SafetyBarrier):
    """A barrier whose robot value is honest but coarse: h + E with error_bound E (h_s in [h, h + E])."""

    E = 0.3

    def robot_evaluate(self, p, tol, h_floor):
        v = super().robot_evaluate(p, tol, h_floor)
        return BarrierValue(v.h + self.E, v.grad, v.hess, v.rho_min, v.n_evaluated, v.error_bound + self.E,
                            v.grad_error_bound, v.hess_error_bound, v.n_derivs)


def test_the_certificate_takes_the_lower_value_at_the_robot(room):
    m, bf = room
    coarse = _LooseAtTheRobot(m, EPS, BETA, R_V)
    model, prm = DoubleIntegrator3D(), Params()
    a = min(prm.a_max, prm.u_max_accel)
    rng = np.random.default_rng(4)
    checked = 0
    for k, p in enumerate(states_near(m, 24, seed=41, d_lo=0.15, d_hi=0.5)):
        # in a random direction at 1.2 m/s, or slowly away from the wall (the least of h_s at the robot:
        # the case the skip test decides from the robot's value alone)
        g = bf.evaluate(p).grad
        u = rng.normal(size=3) if k % 2 else g
        u /= np.linalg.norm(u)
        v = (1.2 if k % 2 else 0.5) * u
        x = np.concatenate([p, v])
        terms = safety_terms(model, x, coarse, prm)
        d = stopping_distance(float(np.linalg.norm(v)), a)
        dense = bf.h_many(p + np.outer(np.linspace(0.0, d, 400), u))
        assert terms.h_cert <= float(dense.min()) - prm.h_margin + 1e-9, (p, terms.h_cert, float(dense.min()))
        checked += 1
    assert checked == 24
