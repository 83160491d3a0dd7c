"""qp_closed.pair_infeasible: two hard rows that cannot be met together in the box, decided in closed form
(Farkas) before the QP's mode enumeration, which took 5-7 ms to find no mode on indoor_500k and
then braked. Where it says infeasible, the enumeration (shared.safety.qp_exact.solve_exact) finds
no mode either, on random instances and on ones built to be just infeasible, and it says so for
nearly all that the enumeration finds none for; the QP brakes exactly where the enumeration finds
no mode, and answers its solution elsewhere (on the code before it: an ImportError)."""

import numpy as np

from shared.safety.cbf import Row
from shared.safety.qp import ConflictAwareQP
from shared.safety.qp_closed import pair_infeasible
from shared.safety.qp_exact import LOOSE_TOL, SmallQP, scale_of, solve_exact


def _problem(rng, G, h):
    m = G.shape[1]
    return SmallQP(r=rng.normal(size=m), G=G, h=h, S=np.zeros((0, m)), s=np.zeros(0), w=np.zeros(0), q=(),
                   lo=-np.ones(m), hi=np.ones(m))


def test_agrees_with_the_enumeration():
    rng = np.random.default_rng(3)
    said = missed = 0
    for k in range(400):
        m = 3
        G = rng.normal(size=(2, m))
        if k % 2:  # just infeasible or just feasible: G_1 nearly opposite G_0, b near the gap
            G[1] = -G[0] * rng.uniform(0.5, 2.0) + 0.05 * rng.normal(size=m)
        h = rng.normal(size=2) * 1.5
        p = _problem(rng, G, h)
        yes = pair_infeasible(p, LOOSE_TOL * scale_of(p))
        sol = solve_exact(p)
        if yes:
            assert sol is None, (G, h)
            said += 1
        elif sol is None:
            missed += 1
    assert said > 40
    assert missed <= 0.05 * (said + missed), (said, missed)


def test_the_qp_brakes_where_the_enumeration_finds_no_mode():
    rng = np.random.default_rng(4)
    lo, hi = -np.ones(3), np.ones(3)
    brake = np.array([0.3, -0.2, 0.1])
    n_inf = 0
    for _ in range(200):
        a0 = rng.normal(size=3)
        a1 = -a0 * rng.uniform(0.5, 2.0) + 0.1 * rng.normal(size=3)
        safety, extra = Row(a0, float(rng.normal()), 0.0), Row(a1, float(rng.normal()), 0.0)
        u_ref = rng.normal(size=3)
        got = ConflictAwareQP(3, max_hard=6).solve(u_ref, safety, lo, hi, brake=brake, hard=[extra])
        p = SmallQP(r=u_ref, G=np.stack([a0, a1]), h=np.array([safety.b, extra.b]), S=np.zeros((0, 3)),
                    s=np.zeros(0), w=np.zeros(0), q=(), lo=lo, hi=hi)
        sol = solve_exact(p)
        if sol is None:
            assert got.status == "safety_infeasible" and np.array_equal(got.u, np.clip(brake, lo, hi))
            n_inf += 1
        else:
            assert got.status == "ok" and np.allclose(got.u, sol.u, atol=1e-9)
    assert n_inf > 20
