"""The QP's exact solver (shared.safety.qp_exact, ConflictAwareQP's default method) against an
independent exact reference (benchmarks.qp_exact.reference: every active set of the QP in
(u, delta), KKT-filtered in float64), on random instances of the rows' shape: the safety and
perception rows and the box, slack cost q = 1 and 2, with and without further hard rows, solved
one by one and as warm-started sequences of related instances (the controller's path).
Target: 0 false infeasibilities, the objective within 1e-9 of the reference. The benchmark
(python -m benchmarks.qp_exact) runs 10,000+ of each."""

import numpy as np
import pytest

from benchmarks.qp_exact import check_against_reference, perturbed, random_instance, solve_qp, solve_reference
from shared.safety.cbf import Row
from shared.safety.qp import ConflictAwareQP
from shared.safety.qp_exact import SmallQP, solve_exact


def _qps(method="proxsuite_kkt"):  # the default
    return {m: ConflictAwareQP(m, max_hard=2, method=method) for m in (2, 3, 4)}


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_independent_instances_match_the_reference(seed):
    rng = np.random.default_rng(1000 + seed)
    qps = _qps()
    out = check_against_reference([random_instance(rng) for _ in range(600)], qps, fresh=True)
    assert out["false_infeasible"] == 0 and out["false_feasible"] == 0, out
    assert out["objective_misses"] == 0, out
    assert out["n_infeasible"] > 0 and out["n_feasible"] > 550  # both kinds were met


@pytest.mark.slow
def test_warm_started_sequences_match_the_reference():
    """Sequences of 20 related ticks (small moves, now and then a jump) through one QP each."""
    rng = np.random.default_rng(80)  # seed 80: the old proxsuite path misses one by 4e-5 (stationarity 0.04)
    qps = _qps()
    insts = []
    for _ in range(30):
        inst = random_instance(rng)
        for t in range(20):
            inst = perturbed(rng, inst, 0.02 if t % 7 else 0.5)
            insts.append(inst)
    out = check_against_reference(insts, qps, fresh=False)
    assert out["false_infeasible"] == 0 and out["false_feasible"] == 0, out
    assert out["objective_misses"] == 0, out
    assert out["warm_hits"] > 0.5 * len(insts), out


def test_the_enumeration_alone_matches_the_reference():
    """method="exact": no proxsuite, the last tick's mode then every mode."""
    rng = np.random.default_rng(5)
    out = check_against_reference([random_instance(rng) for _ in range(200)], _qps("exact"), fresh=False)
    assert out["false_infeasible"] == 0 and out["false_feasible"] == 0 and out["objective_misses"] == 0, out


def test_hard_perception_rows_match_the_reference():
    rng = np.random.default_rng(9)
    qps = _qps()
    n_ok = 0
    for _ in range(150):
        inst = random_instance(rng, n_hard=0)
        ref = solve_reference(inst, hard_perception=True)
        res = solve_qp(qps[len(inst["u_ref"])], inst, hard_perception=True)
        if ref is None:
            assert res.status != "ok"
            continue
        n_ok += 1
        assert res.status == "ok" and res.delta_pi == 0.0 and res.delta_eta == 0.0
        obj = 0.5 * float((res.u - inst["u_ref"]) @ (res.u - inst["u_ref"]))
        assert obj == pytest.approx(ref[0], rel=1e-9, abs=1e-9)
    assert n_ok > 30


def test_a_vertex_only_problem_through_a_tiny_coefficient_is_feasible():
    """The safety row met only at a box vertex, through a coefficient of 0.005, with a further
    hard row through the same vertex: the modes that fix the vertex meet the KKT conditions only
    to ~4e-10 (found by the reference test, a false infeasibility at the first tolerance)."""
    A_s = np.array([1.9482811, -0.05541138, 0.00486476])
    lo, hi = np.array([-1.58979703, -2.20159145, -2.9637684]), np.array([0.55211583, 1.40890853, 1.25440557])
    vertex = np.where(A_s > 0, hi, lo)
    G = np.array([A_s, [-0.06166492, 0.03466034, -0.38111242]])
    p = SmallQP(r=np.array([1.78339833, 0.6694939, 1.0599469]), G=G, h=G @ vertex,
                S=np.array([[-0.75443645, -0.77791474, 1.04918249], [-1.38275974, 0.63978665, -0.95328111]]),
                s=np.array([1.62241354, 1.36157644]), w=np.array([8.8552297, 4.49771986]), q=(2, 2), lo=lo, hi=hi)
    sol = solve_exact(p)
    assert sol is not None
    np.testing.assert_allclose(sol.u, vertex, atol=1e-9)


def test_unattainable_hard_rows_brake():
    qp = ConflictAwareQP(3, max_hard=1)
    lo, hi = np.full(3, -1.0), np.full(3, 1.0)
    brake = np.array([0.0, -0.5, 0.0])
    pi = Row(np.array([0.0, 1.0, 0.0]), 0.3, 0.0)
    res = qp.solve(np.zeros(3), Row(np.array([1.0, 0, 0]), 0.5, 0.1), lo, hi, pi, None, brake=brake,
                   hard=[Row(np.array([-1.0, 0, 0]), 0.0, 0.1)])
    assert res.status == "safety_infeasible" and np.array_equal(res.u, brake)
    # a NaN never comes back "ok"
    res = qp.solve(np.array([np.nan, 0, 0]), Row(np.array([1.0, 0, 0]), 0.5, 0.1), lo, hi, pi, None, brake=brake)
    assert res.status != "ok" and np.array_equal(res.u, brake)


def test_a_safety_row_with_no_say_and_a_pair_row():
    """Open space (the fleet's map row: A = 0, b = -inf) with a pair row: the pair row's projection
    (the first exact version braked here: a false infeasibility, found by tests/fleet)."""
    qp = ConflictAwareQP(3, max_hard=2)
    lo, hi = np.full(3, -2.0), np.full(3, 2.0)
    res = qp.solve(np.array([1.0, 0.5, 0.0]), Row(np.zeros(3), -np.inf, 1.0), lo, hi,
                   hard=[Row(np.zeros(3), -np.inf, 0.5), Row(np.array([-1.0, 0.0, 0.0]), -0.25, 0.1)])
    assert res.status == "ok" and res.lambda_s == 0.0
    np.testing.assert_allclose(res.u, [0.25, 0.5, 0.0], atol=1e-12)
    assert res.lambda_hard[1] == pytest.approx(0.75, abs=1e-12) and res.lambda_hard[0] == 0.0
