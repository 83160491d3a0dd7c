"""The second solve's numba kernel (shared.safety.qp_hard_kernels._hard_answer) against its reference, the
Python of shared.safety.qp_hard (the path ConflictAwareQP._hard_rows_floats took before): the same answer
bitwise (u, the multipliers, the mode, the modes tried) or the same refusal, on random instances with the
first answer as the guess, guesses at the box and on the rows, a last mode from the tick before (some not
valid any more, one with more equalities than m, one with soft rows on), parallel rows (a singular Gram
system), rows the box cannot meet, and NaN or inf anywhere. Then through ConflictAwareQP as filter_input
calls it: its answers carry extra["floats"] and the same bits as the reference."""

import math

import numpy as np
import pytest

from shared.safety.cbf import Row
from shared.safety.qp import ConflictAwareQP
from shared.safety.qp_hard import hard_rows_reference
from shared.safety.qp_hard_kernels import hard_answer
from tests.safety.test_qp_hard_rows import instance


def reference(r, G, h, lo, hi, guess, last):
    return hard_rows_reference(r.tolist(), G.tolist(), h.tolist(), lo.tolist(), hi.tolist(), guess.tolist(), last)


def assert_same(ref, got, what):
    if ref is None:
        assert got is None, what
        return
    assert got is not None, what
    u_r, lam_r, mode_r, n_r = ref
    u_k, lam_k, mode_k, n_k = got
    assert mode_k == mode_r and n_k == n_r, what
    assert u_k == u_r and lam_k == lam_r, what  # bitwise: the same float operations in the same order


def cases(rng, m, n):
    """(r, G, h, lo, hi, guess, last) instances of the second solve, of every kind the docstring names."""
    last = None
    for k in range(n):
        u_ref, rows, lo, hi = instance(rng, m, 1 + k % 5)
        G = np.array([row.A for row in rows])
        h = np.array([row.b for row in rows])
        first = ConflictAwareQP(m).solve(u_ref, rows[0], lo, hi)
        guess = first.u.copy()
        kind = k % 8
        if kind == 1:  # the guess at a corner of the box
            guess = np.where(rng.random(m) < 0.5, lo, hi)
        elif kind == 2 and len(rows) > 2:  # two parallel rows: the Gram system is singular where both bind
            G[2] = 2.0 * G[1]
            h[2] = 2.0 * h[1]
        elif kind == 3:  # a row the box cannot meet
            G[-1] = np.abs(G[-1]) + 0.1
            h[-1] = float(np.abs(G[-1]) @ np.maximum(np.abs(lo), np.abs(hi))) + 1.0
        elif kind == 4:  # a non-finite entry somewhere
            where = rng.integers(4)
            bad = [math.nan, math.inf, -math.inf][k % 3]
            if where == 0:
                u_ref = u_ref.copy()
                u_ref[0] = bad
            elif where == 1:
                G[0, -1] = bad
            elif where == 2:
                h[-1] = bad
            else:
                guess[0] = bad
        elif kind == 5:  # the guess on a row
            j = rng.integers(len(h))
            a = G[j]
            guess = guess + a * (h[j] - float(a @ guess)) / float(a @ a)
        this_last = last
        if k % 11 == 3:
            this_last = (tuple(range(m + 1)), 0)  # more equalities than coordinates
        elif k % 11 == 7:
            this_last = ((0,), 1)  # a mode with a soft row on: not tried on this path
        elif k % 11 == 9:
            this_last = ((2 * m + len(h) + 3,), 0)  # a pool index out of range
        yield u_ref, G, h, lo, hi, guess, this_last
        got = reference(u_ref, G, h, lo, hi, guess, this_last)
        last = got[2] if got is not None else last


@pytest.mark.parametrize("m", [2, 3, 4, 6])
def test_the_kernel_gives_the_reference_bits(m):
    rng = np.random.default_rng(500 + m)
    found = refused = 0
    for n, (r, G, h, lo, hi, guess, last) in enumerate(cases(rng, m, 400)):
        ref = reference(r, G, h, lo, hi, guess, last)
        assert_same(ref, hard_answer(r, G, h, lo, hi, guess, last), (m, n))
        found += ref is not None
        refused += ref is None
    assert found > 60 and refused > 30, (found, refused)  # both outcomes are exercised


def test_through_the_qp_as_filter_input_calls_it():
    rng = np.random.default_rng(9)
    qp = ConflictAwareQP(3, max_hard=6)
    n_floats = 0
    for n in range(300):
        u_ref, rows, lo, hi = instance(rng, 3, 1 + n % 4)
        last = qp._last_mode if qp._mode_key == (3, len(rows), ()) else None
        first = qp.solve(u_ref, rows[0], lo, hi)
        res = qp.solve(u_ref, rows[0], lo, hi, hard=rows[1:], guess=first.u)
        assert res.status == "ok", n
        ref = reference(u_ref, np.array([r.A for r in rows]), np.array([r.b for r in rows]), lo, hi, first.u, last)
        if res.extra.get("floats"):
            n_floats += 1
            assert ref is not None and res.u.tolist() == ref[0] and res.extra["modes_tried"] == ref[3], n
            assert qp._last_mode == ref[2]
        else:
            assert ref is None, n  # handed to qp_exact only where the reference refused too
    assert n_floats > 150


def test_a_row_with_no_say_is_left_out():
    """A safety row with b = -inf (open space) is not among the kernel's rows, as before."""
    qp = ConflictAwareQP(3, max_hard=2)
    lo, hi = -np.ones(3), np.ones(3)
    u_ref = np.array([0.9, -0.2, 0.1])
    safety = Row(np.array([1.0, 0.0, 0.0]), -math.inf, 1.0)
    hard = [Row(np.array([-1.0, 0.0, 0.0]), -0.5, 0.2)]  # u_0 <= 0.5
    first = qp.solve(u_ref, safety, lo, hi)
    res = qp.solve(u_ref, safety, lo, hi, hard=hard, guess=first.u)
    assert res.extra.get("floats") and res.u.tolist() == [0.5, -0.2, 0.1]
    assert res.lambda_s == 0.0 and res.lambda_hard[0] == pytest.approx(0.4)


WARM_SCRIPT = r"""
import json
import numba.core.dispatcher as dispatcher
import numpy as np
from shared.safety.cbf import Row
from shared.safety.dynamics import DoubleIntegrator3D
from shared.safety.qp import ConflictAwareQP
from shared.params import Params
from tests.safety.test_qp_hard_rows import instance

qp = ConflictAwareQP(3, max_hard=6)  # built as a service builds it, before its ticks
lo, hi = DoubleIntegrator3D().u_bounds(Params())  # the model's box: read-only arrays
loads = []
compile_for_args = dispatcher.Dispatcher._compile_for_args
def spy(self, *args, **kwargs):
    loads.append(self.py_func.__module__ + "." + self.py_func.__name__)
    return compile_for_args(self, *args, **kwargs)
dispatcher.Dispatcher._compile_for_args = spy
rng = np.random.default_rng(3)
floats = 0
for n in range(60):
    u_ref, rows, _, _ = instance(rng, 3, 1 + n % 3)
    u_view = np.stack([u_ref, u_ref], axis=1)[:, 0] if n % 2 else u_ref  # a strided view, then a plain array
    first = qp.solve(u_view, rows[0], lo, hi)
    res = qp.solve(u_view, rows[0], lo, hi, hard=rows[1:], guess=first.u)
    floats += bool(res.extra.get("floats"))
print(json.dumps({"loads": loads, "floats": floats, "readonly": not lo.flags.writeable}))
"""


def test_the_second_solve_loads_no_kernel_on_a_tick():
    """With the models' read-only input boxes and a strided u_ref, the kernel runs the signature that
    ConflictAwareQP loaded when it was built: nothing is compiled or loaded on the tick (in a fresh
    interpreter: this one has every signature already). On the code before, the read-only box was a
    second signature, loaded (or compiled) on the first second solve of a run."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    r = subprocess.run([sys.executable, "-c", WARM_SCRIPT], cwd=root, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["readonly"] and out["floats"] > 20, out
    assert out["loads"] == [], out
