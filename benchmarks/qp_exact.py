"""The QP's exact solver against an exact reference, and its cost (issue 29, "An exact QP").

    python -m benchmarks.qp_exact            # 10,000 independent + 10,000 warm-started instances, each method
    python -m benchmarks.qp_exact --quick    # 1,000 + 1,000 (quick/latest.json)

Writes docs/experiments/qp_exact/latest.json: per method ("exact", "proxsuite_kkt", "proxsuite")
the false infeasibilities / feasibilities, objective misses (> 1e-9 relative to max(1, |ref|)),
the worst objective error, the time per solve (median, p99); and the filter step (a drone with
both perception rows on a wall scene, proxsuite against exact in the same run: median, ratio).

The reference, independent of shared.safety.qp_exact: the QP in
(u, delta) as the paper writes it (not the slack-eliminated form), every active set of its
inequalities up to n = m + (number of slacks) rows, each equality-constrained QP solved in float64
and kept when it meets the KKT conditions; the lowest objective among those kept. No active set
meets them only when the problem is infeasible. Also the random instances of the rows' shape
that tests/safety/test_qp_exact.py and benchmarks/qp_exact.py share."""

from __future__ import annotations

import argparse
import itertools
import json
import math
import time

import numpy as np

from benchmarks.provenance import RUN_COMMIT, machine
from benchmarks.results import archive_previous, latest
from shared.maps.splatmap import SplatMap
from shared.params import Params
from shared.safety.barrier import SafetyBarrier
from shared.safety.cbf import Row
from shared.safety.dynamics import Drone, nominal_input
from shared.safety.filter import SafetyFilter
from shared.safety.perception_rows import Directions
from shared.safety.qp import METHODS, ConflictAwareQP


def reference(u_ref, hard_rows, soft_rows, lo, hi, q, hard_perception=False):
    """hard_rows: [(A, b)]; soft_rows: [(A, b, w)]. Returns (objective, u, delta) or None if infeasible."""
    m = len(u_ref)
    if hard_perception:
        hard_rows = list(hard_rows) + [(A, b) for A, b, _ in soft_rows]
        soft_rows = []
    P = len(soft_rows)
    n = m + P
    H = np.zeros((n, n))
    H[:m, :m] = np.eye(m)
    g = np.zeros(n)
    g[:m] = -u_ref
    for k, (_, _, w) in enumerate(soft_rows):
        if q == 2:
            H[m + k, m + k] = 2.0 * w
        else:
            g[m + k] = w
    C, d = [], []
    for A, b in hard_rows:
        C.append(np.concatenate([A, np.zeros(P)]))
        d.append(b)
    for k, (A, b, _) in enumerate(soft_rows):
        e = np.zeros(P)
        e[k] = 1.0
        C.append(np.concatenate([A, e]))
        d.append(b)
        C.append(np.concatenate([np.zeros(m), e]))
        d.append(0.0)
    for i in range(m):
        e = np.zeros(n)
        e[i] = 1.0
        C.append(e)
        d.append(lo[i])
        C.append(-e)
        d.append(-hi[i])
    C, d = np.array(C), np.array(d)
    scale = max(1.0, float(np.abs(C).max()), float(np.abs(d).max()), float(np.abs(u_ref).max()))
    tol = 1e-9 * scale
    best = None
    for k in range(n + 1):
        combs = list(itertools.combinations(range(len(d)), k))
        combos = np.array(combs, dtype=np.int64).reshape(len(combs), k)
        B = len(combos)
        Cw = C[combos]  # [B, k, n]
        K = np.zeros((B, n + k, n + k))
        K[:, :n, :n] = H
        K[:, :n, n:] = -np.transpose(Cw, (0, 2, 1))
        K[:, n:, :n] = Cw
        rhs = np.concatenate([np.broadcast_to(-g, (B, n)), d[combos]], axis=1)
        det = np.linalg.det(K)
        good = np.abs(det) > 1e-14
        if not good.any():
            continue
        K, rhs, Cw, combos = K[good], rhs[good], Cw[good], combos[good]
        sol = np.linalg.solve(K, rhs[..., None])[..., 0]
        for _ in range(2):  # iterative refinement: a vertex fixed through a tiny coefficient
            sol = sol + np.linalg.solve(K, (rhs - np.einsum("bij,bj->bi", K, sol))[..., None])[..., 0]
        x, y = sol[:, :n], sol[:, n:]
        feas = (x @ C.T >= d - tol).all(axis=1)
        dual = (y >= -tol).all(axis=1) if k else np.ones(len(x), dtype=bool)
        stat = x @ H - (np.einsum("bkn,bk->bn", Cw, y) if k else 0.0) + g
        ok = feas & dual & (np.abs(stat).max(axis=1) <= 1e-8 * scale)
        viol = np.maximum((d - x @ C.T).max(axis=1), 0.0)
        for i in np.nonzero(ok)[0]:
            obj = 0.5 * float(x[i] @ H @ x[i]) + float(g @ x[i]) + 0.5 * float(u_ref @ u_ref)
            # the least violation first (within tolerance an ill-conditioned active set can trade
            # feasibility for objective), then the lowest objective
            rank = (round(float(viol[i]) / (1e-3 * tol)), obj)
            if best is None or rank < best[0]:
                best = (rank, obj, x[i, :m].copy(), x[i, m:].copy())
    return None if best is None else best[1:]


def objective_of(u, u_ref, soft_rows, q):
    """The QP's objective at u, with each slack at its best (max(0, b - A u))."""
    out = 0.5 * float((u - u_ref) @ (u - u_ref))
    for A, b, w in soft_rows:
        dlt = max(0.0, b - float(A @ u))
        out += w * (dlt if q == 1 else dlt * dlt)
    return out


def random_instance(rng, m=None, n_hard=None):
    """Rows of the filter's shape: a safety row attainable in the box (sometimes only at a vertex),
    perception rows that may conflict with it (sometimes in the yaw column only, sometimes parallel
    to the safety row), zero components, further hard rows met at an inner point."""
    m = int(rng.choice([2, 3, 4])) if m is None else m
    lo, hi = -rng.uniform(0.3, 3.0, m), rng.uniform(0.3, 3.0, m)
    u_ref = rng.normal(0, 2.0, m)
    A_s = rng.normal(size=m)
    if rng.uniform() < 0.3:
        A_s[rng.integers(m)] = 0.0
    vertex = np.where(A_s > 0, hi, lo)
    kind = rng.integers(5)
    centre = vertex if kind == 0 else vertex * rng.uniform(0.3, 1.0)  # kind 0: only the vertex meets the row
    # kind 0: 1e-9 below the vertex's value, so the feasible set is not a point of round-off size,
    # where a tolerance of 1e-10 on a row with a coefficient of 1e-5 moves u by 1e-5 and the
    # objective by more than 1e-9 (test_qp_exact.py checks the exact vertex itself for feasibility)
    b_s = float(A_s @ centre) - (1e-9 if kind == 0 else rng.uniform(0.0, 1.5))
    if rng.uniform() < 0.02:  # now and then unattainable together with the further hard rows
        centre = -centre
    hard = []
    n_hard = int(rng.integers(0, 3)) if n_hard is None else n_hard
    for _ in range(n_hard):
        A = rng.normal(size=m)
        hard.append(Row(A, float(A @ centre) - rng.uniform(0.0, 1.0) * (kind != 0), 0.1))
    soft = []
    for _ in range(int(rng.choice([1, 2, 2]))):
        A = rng.normal(size=m)
        style = rng.integers(5)
        if style == 0:  # the yaw column only (a drone's rows)
            A = np.zeros(m)
            A[-1] = rng.normal()
        elif style == 1:  # parallel to the safety row, against it
            A = -A_s * rng.uniform(0.2, 2.0)
        soft.append((Row(A, float(rng.normal(0, 2.0)), 0.0), float(rng.uniform(0.05, 10.0))))
    q = int(rng.choice([1, 2]))
    return dict(u_ref=u_ref, safety=Row(A_s, b_s, 0.1), hard=hard, soft=soft, lo=lo, hi=hi, q=q)


def perturbed(rng, inst, size):
    """A related instance (the next tick): every number moved by ~size."""
    def mv(a):
        return a + rng.normal(0, size, np.shape(a))
    m = len(inst["u_ref"])
    A_s = mv(inst["safety"].A)
    b_s = min(float(inst["safety"].b) + rng.normal(0, size),
              float(np.maximum(A_s * inst["lo"], A_s * inst["hi"]).sum()) - 1e-3)
    hard = [Row(mv(r.A), float(r.b) + rng.normal(0, size), 0.1) for r in inst["hard"]]
    soft = [(Row(mv(r.A), float(r.b) + rng.normal(0, size), 0.0), w) for r, w in inst["soft"]]
    return dict(inst, u_ref=mv(inst["u_ref"]), safety=Row(A_s, b_s, 0.1), hard=hard, soft=soft, m=m)


def solve_reference(inst, hard_perception=False):
    hard = [(inst["safety"].A, float(inst["safety"].b))] + [(r.A, float(r.b)) for r in inst["hard"]
                                                           if math.isfinite(r.b)]
    soft = [(r.A, float(r.b), w) for r, w in inst["soft"]]
    return reference(inst["u_ref"], hard, soft, inst["lo"], inst["hi"], inst["q"], hard_perception)


def solve_qp(qp, inst, hard_perception=False):
    """Through ConflictAwareQP.solve, as the filter calls it."""
    soft = inst["soft"]
    pi = soft[0][0] if soft else None
    eta = soft[1][0] if len(soft) > 1 else None
    w_pi = soft[0][1] if soft else 1.0
    w_eta = soft[1][1] if len(soft) > 1 else 1.0
    return qp.solve(inst["u_ref"], inst["safety"], inst["lo"], inst["hi"], pi, eta, w_pi=w_pi, w_eta=w_eta,
                    q=inst["q"], hard_perception=hard_perception, hard=inst["hard"])


def _stationarity(res, inst, hard_perception=False):
    """max |u - u_ref - lambda_s A_s - sum lambda_k A_k - lambda_pi A_pi - lambda_eta A_eta + mu+ - mu-|,
    and the slacks' conditions (q w delta^(q-1) = lambda + nu), in the paper's Lagrangian."""
    stat = res.u - inst["u_ref"] - res.lambda_s * inst["safety"].A + res.mu_plus - res.mu_minus
    for lam, r in zip(res.lambda_hard, inst["hard"], strict=True):
        stat = stat - lam * r.A
    out = float(np.abs(stat - sum(l * r.A for l, (r, _) in zip((res.lambda_pi, res.lambda_eta), inst["soft"],
                                                                    strict=False))).max())
    if not hard_perception:
        for (r, w), lam, nu, d in zip(inst["soft"], (res.lambda_pi, res.lambda_eta), (res.nu_pi, res.nu_eta),
                                      (res.delta_pi, res.delta_eta), strict=False):
            grad = w if inst["q"] == 1 else 2.0 * w * d
            out = max(out, abs(grad - lam - nu), max(0.0, float(r.b - r.A @ res.u) - d))
    return out


def check_against_reference(insts, qps, fresh, keep_times=False, refs=None):
    """Solve each instance with qps[m] (fresh: forget the warm start first) and compare with the
    reference (refs: the references of insts, computed once for several methods)."""
    out = dict(n=len(insts), n_feasible=0, n_infeasible=0, false_infeasible=0, false_feasible=0,
               objective_misses=0, max_objective_error=0.0, max_stationarity=0.0, min_hard_residual=math.inf,
               warm_hits=0, misses=[])
    times, feasible = [], []
    for n, inst in enumerate(insts):
        qp = qps[len(inst["u_ref"])]
        if fresh:
            qp._last_mode = None
            qp._initialised = False
        t0 = time.perf_counter()
        res = solve_qp(qp, inst)
        times.append(time.perf_counter() - t0)
        ref_n = solve_reference(inst) if refs is None else refs[n]
        out["warm_hits"] += bool(res.extra.get("warm_hit"))
        ref = ref_n
        feasible.append(ref is not None)
        if ref is None:
            out["n_infeasible"] += 1
            out["false_feasible"] += res.status == "ok"
            continue
        out["n_feasible"] += 1
        if res.status != "ok":
            out["false_infeasible"] += 1
            out["misses"].append((n, res.status))
            continue
        soft = [(r.A, float(r.b), w) for r, w in inst["soft"]]
        obj = objective_of(res.u, inst["u_ref"], soft, inst["q"])
        err = abs(obj - ref[0]) / max(1.0, abs(ref[0]))
        out["max_objective_error"] = max(out["max_objective_error"], err)
        if err > 1e-9:
            out["objective_misses"] += 1
            out["misses"].append((n, err))
        out["max_stationarity"] = max(out["max_stationarity"], _stationarity(res, inst))
        out["min_hard_residual"] = min(out["min_hard_residual"], res.safety_residual,
                                       *[float(v) for v in res.hard_residuals])
    if keep_times:
        t = np.array(times) * 1e6
        ok = np.array(feasible)
        out["solve_us"] = dict(median=float(np.median(t)), p99=float(np.percentile(t, 99)), max=float(t.max()))
        out["solve_us_feasible"] = dict(median=float(np.median(t[ok])), p99=float(np.percentile(t[ok], 99)))
        if (~ok).any():
            out["solve_us_infeasible"] = dict(median=float(np.median(t[~ok])), p99=float(np.percentile(t[~ok], 99)))
    return out


def _wall_map(n, seed):
    """Thin splats on two perpendicular walls and a floor (as tests/builders.wall_map)."""
    rng = np.random.default_rng(seed)
    k = n // 3
    a = np.stack([np.zeros(k), rng.uniform(-3, 3, k), rng.uniform(0, 2, k)], 1)
    b = np.stack([rng.uniform(0, 3, k), np.full(k, 1.5), rng.uniform(0, 2, k)], 1)
    c = np.stack([rng.uniform(-3, 3, n - 2 * k), rng.uniform(-3, 3, n - 2 * k), np.zeros(n - 2 * k)], 1)
    scales = np.vstack([np.tile([0.004, 0.03, 0.03], (k, 1)), np.tile([0.03, 0.004, 0.03], (k, 1)),
                        np.tile([0.03, 0.03, 0.004], (n - 2 * k, 1))]) * rng.uniform(0.7, 1.3, (n, 1))
    return SplatMap.from_activated(np.vstack([a, b, c]), np.tile([1.0, 0, 0, 0], (n, 1)), scales,
                                   np.full(n, 0.9), np.full((n, 3), 0.5))


def filter_step_timing(n_runs=4, n_steps=200):
    """The drone's filter step with both perception rows, each QP method on the same states
    (a closed loop driven by the exact method, replayed through each), in one process."""
    sm = _wall_map(6000, 21)
    prm = Params(beta=50.0, w_pi=10.0, w_eta=10.0)
    fast = SafetyBarrier(sm, prm.eps, prm.beta, prm.r_v)
    model = Drone()
    rng = np.random.default_rng(3)
    filters = {meth: SafetyFilter(model, fast, prm) for meth in METHODS}
    for meth, f in filters.items():
        f.qp = ConflictAwareQP(model.m, method=meth)
    step_ms = {meth: [] for meth in METHODS}
    qp_ms = {meth: [] for meth in METHODS}
    statuses = {meth: 0 for meth in METHODS}
    max_du = 0.0
    for _ in range(n_runs):
        x = model.state_from(np.array([rng.uniform(-2.5, -0.8), rng.uniform(-2.0, 1.0), 1.0]), heading=0.0)
        goal = np.array([rng.uniform(0.3, 2.5), rng.uniform(-2.0, 2.0), rng.uniform(0.5, 1.5)])
        d = rng.normal(size=3)
        dirs = Directions(d / np.linalg.norm(d), np.array([0.0, 1.0, 0.0]), 1.0)
        for f in filters.values():
            f.reset()
            f.qp = ConflictAwareQP(model.m, method=f.qp.method)
        for _ in range(n_steps):
            u_ref = nominal_input(model, x, goal, prm)
            outs = {}
            for meth, f in filters.items():
                r = f.step(x, u_ref, dirs)
                outs[meth] = r
                step_ms[meth].append(r.step_ms)
                qp_ms[meth].append(r.info["qp_ms"])
                statuses[meth] += r.status != "ok"
            max_du = max(max_du, float(np.abs(outs["exact"].u - outs["proxsuite_kkt"].u).max()))
            x = model.step(x, outs["exact"].u, 0.02)
    base = float(np.median(step_ms["proxsuite"]))
    return {meth: dict(step_ms_median=float(np.median(step_ms[meth])),
                       step_ms_p99=float(np.percentile(step_ms[meth], 99)),
                       qp_ms_median=float(np.median(qp_ms[meth])), qp_ms_p99=float(np.percentile(qp_ms[meth], 99)),
                       not_ok=statuses[meth], ratio_to_proxsuite=float(np.median(step_ms[meth])) / base)
            for meth in METHODS} | {"max_abs_du_exact_vs_proxsuite_kkt": max_du, "n_steps": n_runs * n_steps}


def instances(n, seed, sequences):
    rng = np.random.default_rng(seed)
    if not sequences:
        return [random_instance(rng) for _ in range(n)]
    out = []
    while len(out) < n:
        inst = random_instance(rng)
        for t in range(20):
            inst = perturbed(rng, inst, 0.02 if t % 7 else 0.5)
            out.append(inst)
    return out[:n]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--n", type=int, default=None)
    args = ap.parse_args(argv)
    n = args.n or (1000 if args.quick else 10000)
    doc = dict(commit=RUN_COMMIT, machine=machine(), n=n, methods={m: {} for m in METHODS})
    for seq in (False, True):
        insts = instances(n, 29 + seq, seq)
        t0 = time.perf_counter()
        refs = [solve_reference(inst) for inst in insts]
        print(f"reference: {len(insts)} instances in {time.perf_counter() - t0:.0f} s", flush=True)
        for meth in METHODS:
            qps = {m: ConflictAwareQP(m, max_hard=2, method=meth) for m in (2, 3, 4)}
            t0 = time.perf_counter()
            out = check_against_reference(insts, qps, fresh=not seq, keep_times=True, refs=refs)
            out["misses"] = out["misses"][:20]
            out["wall_s"] = time.perf_counter() - t0
            name = "warm_sequences" if seq else "independent"
            doc["methods"][meth][name] = out
            print(f"{meth:14s} {name:15s} feasible {out['n_feasible']:5d} infeasible {out['n_infeasible']:4d} "
                  f"false-inf {out['false_infeasible']:3d} false-feas {out['false_feasible']:3d} "
                  f"obj>1e-9 {out['objective_misses']:3d} max err {out['max_objective_error']:.1e} "
                  f"solve us median {out['solve_us']['median']:.0f} p99 {out['solve_us']['p99']:.0f} "
                  f"(feasible {out['solve_us_feasible']['median']:.0f} / {out['solve_us_feasible']['p99']:.0f})",
                  flush=True)
    doc["filter_step"] = filter_step_timing(2 if args.quick else 4)
    for meth in METHODS:
        f = doc["filter_step"][meth]
        print(f"filter step {meth:14s} median {f['step_ms_median']:.3f} ms p99 {f['step_ms_p99']:.3f} "
              f"(QP {f['qp_ms_median']:.3f} / {f['qp_ms_p99']:.3f}) ratio {f['ratio_to_proxsuite']:.2f} "
              f"not ok {f['not_ok']}")
    path = latest("qp_exact", quick=args.quick)
    archive_previous(path)
    path.write_text(json.dumps(doc, indent=2, default=float))
    print("wrote", path)


if __name__ == "__main__":
    main()
