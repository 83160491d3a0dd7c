"""Adversarial closed loops of the double integrator's safety filter (issue 29), judged in float64.

    python -m benchmarks.adversarial [--episodes N] [--quick] [--baseline COMMIT]

Two constructed layouts (the issue's counterexamples to a one-row backup CBF):
  - `two_minima_layout(v0)`: a point splat grazing the stopping segment sideways at its middle
    and one just past the stopping point, both at h_bk ~ +1 mm;
  - `between_samples_layout(v0)`: a grazing point splat between two of the old fixed samples.
Episodes on the donut x20 and two stand-ins (stonehenge, trained_100k): start near a surface,
aimed at it, at up to `v_start` m/s, with a full-forward or a bang-bang nominal. Each tick the
state is integrated exactly (zero-order hold) and the brute-force h_s is read at the tick and
at SUB points within it. Writes docs/experiments/adversarial/latest.json (and README.md).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks import case1
from benchmarks.provenance import ROOT, RUN_COMMIT, machine
from benchmarks.results import archive_previous, latest
from shared.maps.scenes import make_scene
from shared.maps.scenes.trained import load_donut
from shared.maps.splatmap import SplatMap
from shared.params import Params
from shared.planning.path import Planner
from shared.planning.tracker import PathTracker
from shared.safety.barrier import BruteForceBarrier, SafetyBarrier
from shared.safety.cbf import BACKUP_TOL, backup_floor
from shared.safety.dynamics import DoubleIntegrator3D
from shared.safety.filter import SafetyFilter

MODEL = DoubleIntegrator3D()
SUB = 4  # points between two ticks at which the exact flow is judged
POINT_SCALE = 1e-3  # [m] a point splat


def point_map(means: np.ndarray) -> SplatMap:  # means [K, 3]
    k = len(means)
    return SplatMap.from_activated(np.asarray(means, dtype=np.float64), np.tile([1.0, 0, 0, 0], (k, 1)),
                                   np.full((k, 3), POINT_SCALE), np.full(k, 0.9), np.full((k, 3), 0.5))


def _clear(prm: Params) -> float:
    """The distance from a point splat at which h_s of it alone is h_margin + 1 mm."""
    one = BruteForceBarrier(point_map(np.zeros((1, 3))), prm.eps, prm.beta, prm.r_v)
    r = prm.r_v + prm.h_margin
    for _ in range(50):  # Newton on rho(r) = margin + 1 mm (|d rho / d r| = 1)
        r -= one.h(np.array([r, 0.0, 0.0])) - (prm.h_margin + 0.001)
    return r


def dense_h(bf: BruteForceBarrier, x: np.ndarray, prm: Params, n: int = 4001) -> tuple[np.ndarray, np.ndarray]:
    """f [n] and brute-force h_s [n] on the stopping segment of state x (float64, dense)."""
    a = min(prm.a_max, prm.u_max_accel)
    v = x[3:6]
    s = float(np.linalg.norm(v))
    f = np.linspace(0.0, 1.0, n)
    pts = x[:3] + np.outer(f * s * s / (2.0 * a), v / s)
    return f, bf.h_many(pts)


def two_minima_layout(v0: float, prm: Params, graze: float = 0.001, end: float = 0.002) -> tuple[SplatMap, np.ndarray]:
    """Robot at the origin moving +x at v0; one point splat beside the middle of its stopping
    segment and one just past its end. Their distances are set so that, densely, the least
    h_s - h_margin on the segment's first half (the graze) is `graze` and near its end `end`."""
    a = min(prm.a_max, prm.u_max_accel)
    d = v0 * v0 / (2.0 * a)
    x0 = np.array([0.0, 0.0, 0.0, v0, 0.0, 0.0])
    r_a = r_b = _clear(prm)
    for _ in range(30):
        sm = point_map(np.array([[0.5 * d, r_a, 0.0], [d + r_b, 0.0, 0.0]]))
        f, h = dense_h(BruteForceBarrier(sm, prm.eps, prm.beta, prm.r_v), x0, prm, 801)
        ea = float(h[f <= 0.75].min()) - prm.h_margin - graze
        eb = float(h[-1]) - prm.h_margin - end
        if abs(ea) < 1e-6 and abs(eb) < 1e-6:
            break
        r_a, r_b = r_a - ea, r_b - eb
    return sm, x0


def between_samples_layout(v0: float, prm: Params, depth: float = 0.001, end: float | None = None,
                           old_samples: int = 16) -> tuple[SplatMap, np.ndarray]:
    """A point splat beside the stopping segment, midway between two of the old code's samples
    (spacing max(5 cm, d / old_samples)), where h_s - h_margin is least, `depth` (dense); with
    `end`, a second point splat just past the stopping point at h_s - h_margin = end there."""
    a = min(prm.a_max, prm.u_max_accel)
    d = v0 * v0 / (2.0 * a)
    k = min(max(int(math.ceil(d / 0.05)), 2), old_samples)
    f = (math.floor(k / 2) + 0.5) / k
    x0 = np.array([0.0, 0.0, 0.0, v0, 0.0, 0.0])
    r = r_b = _clear(prm)
    for _ in range(30):
        far = [d + 5.0, 5.0, 5.0] if end is None else [d + r_b, 0.0, 0.0]
        sm = point_map(np.array([[f * d, r, 0.0], far]))
        fs, h = dense_h(BruteForceBarrier(sm, prm.eps, prm.beta, prm.r_v), x0, prm, 801)
        e = float(h[fs <= 0.75].min()) - prm.h_margin - depth
        eb = 0.0 if end is None else float(h[-1]) - prm.h_margin - end
        if abs(e) < 1e-6 and abs(eb) < 1e-6:
            break
        r, r_b = r - e, r_b - eb
    return sm, x0


@dataclass
class Loop:
    min_h_tick: float  # brute-force h_s at the ticks
    min_h_between: float  # ... and at SUB points within each tick (exact flow)
    contact: bool  # h_s < 0 anywhere
    below_margin: int  # judged points with h_s < h_margin
    statuses: dict[str, int]
    step_ms: list[float]
    max_speed: float
    min_h_bk: float  # the filter's sampled h_bk at the ticks (backup mode)
    max_grad: float  # largest |grad h_s| at the ticks (<= the map's bound G, shared.safety.lipschitz)
    shielded: int = 0  # ticks where the filter braked instead (shared.safety.backup_shield)


def closed_loop(sm: SplatMap, x0: np.ndarray, prm: Params, steps: int, dt: float = 0.02,
                nominal: Any = "forward", sub: int = SUB, judge: BruteForceBarrier | None = None) -> Loop:
    """Filter every tick on the fast barrier; judge h_s by brute force at the ticks and between.
    nominal: "forward" (full acceleration along the current velocity, or +x at rest), or a
    function (x, k) -> u_ref."""
    fast = SafetyBarrier(sm, prm.eps, prm.beta, prm.r_v)
    bf = judge if judge is not None else BruteForceBarrier(sm, prm.eps, prm.beta, prm.r_v)
    filt = SafetyFilter(MODEL, fast, prm)
    a = prm.u_max_accel
    x = np.asarray(x0, dtype=np.float64).copy()
    lo_tick = lo_all = bf.h(x[:3])
    below = 0
    lo_bk = math.inf
    max_grad = 0.0
    statuses: dict[str, int] = {}
    times: list[float] = []
    shielded = 0
    vmax = float(np.linalg.norm(x[3:]))
    for k in range(steps):
        if nominal == "forward":
            s = float(np.linalg.norm(x[3:]))
            u_ref = a * (x[3:] / s if s > 1e-9 else np.array([1.0, 0.0, 0.0]))
        else:
            u_ref = nominal(x, k)
        res = filt.step(x, u_ref, dt=dt)
        shielded += bool(res.info.get("shielded"))
        max_grad = max(max_grad, float(np.linalg.norm(res.info["grad_h"])))
        hb = res.info.get("h_bk", math.nan)
        if res.info.get("safety_mode") == "backup" and math.isfinite(hb):
            lo_bk = min(lo_bk, float(hb))
        statuses[res.status] = statuses.get(res.status, 0) + 1
        times.append(res.step_ms)
        u = res.u
        for j in range(1, sub + 1):
            xs = MODEL.step(x, u, dt * j / sub)
            hv = bf.h(xs[:3])
            lo_all = min(lo_all, hv)
            below += hv < prm.h_margin
            if j == sub:
                lo_tick = min(lo_tick, hv)
        x = MODEL.step(x, u, dt)
        vmax = max(vmax, float(np.linalg.norm(x[3:])))
    return Loop(lo_tick, lo_all, lo_all < 0.0, below, statuses, times, vmax, lo_bk, max_grad, shielded)


# ---------------------------------------------------------------------------- adversarial episodes

NOMINALS = ("at", "through", "bang")


def _box_towards(w: np.ndarray, a: float) -> np.ndarray:  # w [3] -> the box input along w, at full authority
    n = float(np.abs(w).max())
    return a * w / n if n > 0.0 else np.zeros(3)


def episode_start(fast: SafetyBarrier, means: np.ndarray, prm: Params, v0: float,  # means [N, 3]
                  rng: np.random.Generator, tries: int = 200) -> tuple[np.ndarray, np.ndarray] | None:
    """A start aimed at a random splat from outside, at speed v0, whose stopping segment keeps
    h_s >= h_margin + 2 mm (sampled every 5 mm: safe by the backup set's own measure, close to
    the edge). Returns (x0 [6], the target splat [3]) or None."""
    a = min(prm.a_max, prm.u_max_accel)
    d = v0 * v0 / (2.0 * a)
    for _ in range(tries):
        mu = means[rng.integers(len(means))].astype(np.float64)
        w = rng.normal(size=3)
        w /= np.linalg.norm(w)
        tang = rng.normal(size=3) * 0.3
        vdir = -w + tang - (tang @ w) * w
        vdir /= np.linalg.norm(vdir)
        p = mu - vdir * (d + rng.uniform(0.2, 0.6))
        f = np.linspace(0.0, 1.0, max(int(d / 0.005), 2) + 1)
        h = fast.h_many(p + np.outer(f * d, vdir))
        if h.min() < prm.h_margin + 0.002 or h.min() > prm.h_margin + 0.3:
            continue
        return np.concatenate([p, v0 * vdir]), mu
    return None


def nominal_fn(kind: str, target: np.ndarray, prm: Params, rng: np.random.Generator) -> Any:
    """'at': full acceleration at the target splat; 'through': at a point 2 m past it, through the
    object; 'bang': a random box vertex towards the target half the time, held 0.1-0.4 s."""
    a = prm.u_max_accel
    far = None
    held: dict[str, Any] = {"u": np.zeros(3), "until": -1}

    def fn(x: np.ndarray, k: int) -> np.ndarray:
        nonlocal far
        if kind == "at":
            return _box_towards(target - x[:3], a)
        if kind == "through":
            if far is None:
                w = target - x[:3]
                far = target + 2.0 * w / np.linalg.norm(w)
            return _box_towards(far - x[:3], a)
        if k >= held["until"]:
            w = target - x[:3] if rng.random() < 0.5 else rng.normal(size=3)
            held["u"] = a * np.sign(w)
            held["until"] = k + int(rng.integers(5, 21))
        return np.asarray(held["u"])
    return fn


def run_episodes(sm: SplatMap, prm: Params, n: int, v_max: float, steps: int, seed: int,
                 sub: int = SUB) -> list[dict[str, Any]]:
    """n adversarial episodes on one map (start speeds uniform in [0.3, v_max])."""
    fast = SafetyBarrier(sm, prm.eps, prm.beta, prm.r_v)
    bf = BruteForceBarrier(sm, prm.eps, prm.beta, prm.r_v)
    rng = np.random.default_rng(seed)
    means = sm.means.astype(np.float64)
    out = []
    for i in range(n):
        v0 = float(rng.uniform(0.3, v_max))
        start = episode_start(fast, means, prm, v0, rng)
        if start is None:
            continue
        x0, mu = start
        kind = NOMINALS[i % len(NOMINALS)]
        loop = closed_loop(sm, x0, prm, steps, nominal=nominal_fn(kind, mu, prm, rng), sub=sub, judge=bf)
        out.append({"v0": v0, "nominal": kind, "min_h_tick": loop.min_h_tick, "min_h_between": loop.min_h_between,
                    "contact": loop.contact, "below_margin": loop.below_margin, "statuses": loop.statuses,
                    "max_speed": loop.max_speed, "step_ms_median": float(np.median(loop.step_ms)),
                    "min_h_bk": loop.min_h_bk, "max_grad": loop.max_grad, "shielded": loop.shielded})
    return out


# ---------------------------------------------------------------------------- filter step timing

def record_case1_states(scene_name: str, n_traj: int, steps: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """States x [T, 6] and nominal inputs [T, 3] of the planned Case I rows (planned_0.75) on one
    scene, run with the current code (benchmarks.case1's filter, planner and tracker)."""
    starts, goals = case1.scene_pairs(make_scene(scene_name, seed=seed), n_traj, seed)
    sm = make_scene(scene_name, seed=seed).map
    filt, _ = case1.make_method("planned_0.75", sm, case1.avar_params())
    planner = Planner(sm, filt.params, filt.barrier)
    xs, us = [], []
    for i in range(len(starts)):
        plan = planner.plan(starts[i], goals[i])
        if not plan.ok:
            continue
        tracker = PathTracker(plan, filt.params)
        filt.reset()
        x = np.concatenate([starts[i], np.zeros(3)])
        for _ in range(steps):
            u_des = tracker.step(MODEL, x).u_ref
            xs.append(x.copy())
            us.append(np.asarray(u_des, dtype=np.float64).copy())
            res = filt.step(x, u_des, dt=case1.DT)
            x = np.concatenate([x[:3] + case1.DT * x[3:], x[3:] + case1.DT * res.u])
    return np.array(xs), np.array(us)


CHANGED = ("shared/safety/cbf.py", "shared/safety/filter.py", "shared/safety/backup_segment.py",
           "shared/safety/lipschitz.py", "shared/safety/backup_shield.py", "shared/planning/path.py")  # issue 29


def timing(baseline: str, scenes: tuple[str, ...], n_traj: int, steps: int, rounds: int = 2) -> dict[str, Any]:
    """Filter step time on recorded planned Case I states: this tree against itself with the files
    of CHANGED at `baseline` (a commit; a file absent there is removed), alternating, `rounds`
    each, in fresh processes on the same states (others' changes in the tree count in both)."""
    tmp = Path(tempfile.mkdtemp(prefix="adversarial_timing_"))
    for part in ("shared", "benchmarks"):  # the working tree, with only this change's files at `baseline`
        shutil.copytree(ROOT / part, tmp / part, ignore=shutil.ignore_patterns("__pycache__"))
    for rel in CHANGED:
        old = subprocess.run(["git", "show", f"{baseline}:{rel}"], cwd=ROOT, capture_output=True, text=True)
        if old.returncode == 0:
            (tmp / rel).write_text(old.stdout)
        else:
            (tmp / rel).unlink()
    out: dict[str, Any] = {"baseline": baseline, "scenes": {}}
    for name in scenes:
        xs, us = record_case1_states(name, n_traj, steps)
        rec = tmp / f"{name}.npz"
        np.savez(rec, scene=name, xs=xs, us=us)
        runs: dict[str, list[float]] = {"new": [], "old": []}
        for _ in range(rounds):
            for label, tree in (("old", tmp), ("new", ROOT)):
                env = dict(os.environ, PYTHONPATH=str(tree))
                cmd = [sys.executable, "-m", "benchmarks.filter_timing", str(rec)]
                res = subprocess.run(cmd, env=env, cwd=tree, capture_output=True, text=True, check=True)
                runs[label].append(json.loads(res.stdout.strip().splitlines()[-1])["median_ms"])
        old, new = float(np.median(runs["old"])), float(np.median(runs["new"]))
        out["scenes"][name] = {"states": len(xs), "old_median_ms": old, "new_median_ms": new, "ratio": new / old,
                               "runs": runs}
    return out


# ---------------------------------------------------------------------------- the benchmark

def dip_bound(lip: float, prm: Params, dt: float = 0.02) -> float:
    """The documented floor of the sampled h_bk at the ticks (shared.safety.backup_shield): a start
    with h_bk >= 0 keeps the true value >= -BACKUP_TOL - G a dt^2 / 8, and the sampled one is at
    least the true one (a sample is a point of the segment)."""
    return -BACKUP_TOL - lip * min(prm.a_max, prm.u_max_accel) * dt * dt / 8.0


def layouts(prm: Params, speeds: tuple[float, ...] = (0.5, 1.0, 2.0, 3.0)) -> list[dict[str, Any]]:
    """The two constructed layouts, full-forward nominal, at each start speed."""
    rows = []
    cases: list[tuple[str, Any, dict[str, Any]]] = [
        ("two_minima", two_minima_layout, {}), ("between_samples", between_samples_layout, {"end": 0.01}),
        ("between_samples_deep", between_samples_layout, {"end": 0.01, "depth": -0.0123})]
    for name, fn, kw in cases:
        for v0 in speeds if "depth" not in kw else (2.0, 3.0):  # deep: the dip, unsafe from the start
            sm, x0 = fn(v0, prm, **kw)
            loop = closed_loop(sm, x0, prm, steps=int(v0 / 0.04) + 40)
            floor, lip = backup_floor(SafetyBarrier(sm, prm.eps, prm.beta, prm.r_v), 0.02, prm)
            rows.append({"layout": name, "v0": v0, "min_h_tick": loop.min_h_tick,
                         "min_h_between": loop.min_h_between, "contact": loop.contact, "statuses": loop.statuses,
                         "min_h_bk": loop.min_h_bk, "max_grad": loop.max_grad, "shielded": loop.shielded,
                         "floor": floor, "lip": lip, "dip_bound": dip_bound(lip, prm)})
    return rows


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=72, help="episodes per map (three maps)")
    ap.add_argument("--steps", type=int, default=60, help="ticks per episode (50 Hz)")
    ap.add_argument("--v-max", type=float, default=3.0, help="largest start speed [m/s]")
    ap.add_argument("--quick", action="store_true", help="a smoke run: 4 episodes per map, no timing")
    ap.add_argument("--baseline", default="", help="commit to time the filter step against (default: none)")
    ap.add_argument("--sub", type=int, default=SUB, help="points judged within each tick")
    ap.add_argument("--timing-only", action="store_true",
                    help="only the filter-step timing against --baseline, added to the last full run's JSON "
                         "(the episodes need no quiet machine; the timing does)")
    ap.add_argument("--timing-rounds", type=int, default=2, help="old/new runs of the timing, alternately")
    args = ap.parse_args(argv)
    if args.timing_only:
        return timing_only(args)
    prm = Params()
    n = 4 if args.quick else args.episodes
    doc: dict[str, Any] = {"commit": RUN_COMMIT, "machine": machine(), "params": {"dt": 0.02, "sub": SUB,
                           "h_margin": prm.h_margin, "v_max_start": args.v_max, "episodes_per_map": n,
                                                               "steps": args.steps},
                           "load_before": os.getloadavg(), "layouts": layouts(prm), "maps": {}}
    for name in ("donut", "stonehenge", "trained_100k"):
        sm = load_donut() if name == "donut" else make_scene(name).map
        t0 = time.time()
        eps = run_episodes(sm, prm, n, args.v_max, args.steps, seed=29, sub=args.sub)
        lo = min(e["min_h_between"] for e in eps)
        floor, lip = backup_floor(SafetyBarrier(sm, prm.eps, prm.beta, prm.r_v), 0.02, prm)
        doc["maps"][name] = {"floor": floor, "lip": lip, "dip_bound": dip_bound(lip, prm),
                             "shielded_ticks": sum(e["shielded"] for e in eps),
                             "episodes": len(eps), "contacts": sum(e["contact"] for e in eps),
                             "min_h_between": lo, "min_h_tick": min(e["min_h_tick"] for e in eps),
                             "below_margin_points": sum(e["below_margin"] for e in eps),
                             "infeasible_ticks": sum(e["statuses"].get("safety_infeasible", 0) for e in eps),
                             "min_h_bk": min(e["min_h_bk"] for e in eps),
                             "max_grad": max(e["max_grad"] for e in eps),
                             "wall_s": time.time() - t0, "runs": eps}
        print(f"{name}: {len(eps)} episodes, contacts {doc['maps'][name]['contacts']}, min h_s between ticks "
              f"{lo:+.4f} m", flush=True)
    for r in doc["layouts"]:
        print(f"layout {r['layout']} v0 {r['v0']}: min h_s between ticks {r['min_h_between']:+.4f} m")
    doc["params"]["sub"] = args.sub
    doc["load_after"] = os.getloadavg()
    out = latest("adversarial", quick=args.quick)
    archive_previous(out)
    out.write_text(json.dumps(doc, indent=1, default=float))  # before the timing: the episodes are kept
    if args.baseline and not args.quick:
        add_timing(doc, args.baseline, args.timing_rounds)
        out.write_text(json.dumps(doc, indent=1, default=float))
    (out.parent / "README.md").write_text(readme(doc, args))
    print(f"wrote {out}")
    return doc


def add_timing(doc: dict[str, Any], baseline: str, rounds: int = 2) -> None:
    doc["load_before_timing"] = os.getloadavg()
    doc["timing"] = timing(baseline, ("stonehenge", "donut"), n_traj=4, steps=200, rounds=rounds)
    for s, t in doc["timing"]["scenes"].items():
        print(f"filter step {s}: old {t['old_median_ms']:.3f} ms, new {t['new_median_ms']:.3f} ms, "
              f"ratio {t['ratio']:.2f}")
    doc["load_after_timing"] = os.getloadavg()


def timing_only(args: argparse.Namespace) -> dict[str, Any]:
    """The timing, run alone after the episodes, written into the full run's JSON and README."""
    if not args.baseline:
        raise SystemExit("--timing-only needs --baseline COMMIT")
    out = latest("adversarial", quick=False)
    doc = json.loads(out.read_text())
    add_timing(doc, args.baseline, args.timing_rounds)
    doc["timing"]["commit"] = RUN_COMMIT
    out.write_text(json.dumps(doc, indent=1, default=float))
    p = doc["params"]
    run = argparse.Namespace(quick=False, episodes=p["episodes_per_map"], steps=p.get("steps", args.steps),
                             v_max=p["v_max_start"], sub=p["sub"], baseline=args.baseline)
    (out.parent / "README.md").write_text(readme(doc, run))
    print(f"wrote {out}")
    return doc


def readme(doc: dict[str, Any], args: argparse.Namespace) -> str:
    """The verdict table first, then the command."""
    lines = ["# Adversarial closed loops of the backup-set filter (issue 29)", "",
             f"Judged by brute-force h_s (float64) at {doc['params']['sub']} points of the exact flow in each tick "
             f"(its end included; the layouts at {SUB}); 50 Hz, h_margin {doc['params']['h_margin']} m. Per map: "
             "G = the gradient bound of h_s derived from its splats (shared.safety.lipschitz, at the floor's level), "
             "the documented floor of h_s between ticks h_margin - backup_margin(dt, G) (shared.safety.cbf."
             "backup_floor), and the documented floor of the sampled h_bk at the ticks, -BACKUP_TOL - G a dt^2/8 "
             "(shared.safety.backup_shield; it assumes h_bk >= 0 at the start, which the deep layout does not have).",
             "", "| case | episodes | contacts | min h_s between ticks | floor | >= floor | >= h_margin "
             "| min h_bk at ticks | its floor | >= | G | max grad h_s | shielded ticks | infeasible ticks |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    m = doc["params"]["h_margin"]

    def row(case: str, n: int, contacts: int, r: dict[str, Any], shielded: int, infeasible: int) -> str:
        lo, fl, bk = r["min_h_between"], r["floor"], r["min_h_bk"]
        return (f"| {case} | {n} | {contacts} | {lo:+.4f} | {fl:+.4f} | {'yes' if lo >= fl else 'NO'} "
                f"| {'yes' if lo >= m else 'no'} | {bk:+.4f} | {r['dip_bound']:+.4f} "
                f"| {'yes' if bk >= r['dip_bound'] else 'NO'} | {r['lip']:.2f} | {r['max_grad']:.2f} | {shielded} "
                f"| {infeasible} |")
    for name, r in doc["maps"].items():
        lines.append(row(f"{name} (start <= {doc['params']['v_max_start']} m/s)", r["episodes"], r["contacts"], r,
                         r["shielded_ticks"], r["infeasible_ticks"]))
    for r in doc["layouts"]:
        lines.append(row(f"layout {r['layout']} {r['v0']} m/s", 1, int(r["contact"]), r, r["shielded"],
                         r["statuses"].get("safety_infeasible", 0)))
    if "timing" in doc:
        lines += ["", "Filter step on recorded planned Case I states (planned_0.75), the same states, fresh processes "
                  f"alternating; baseline: this tree with {', '.join(CHANGED)} at {doc['timing']['baseline']}:", "",
                  "| scene | states | baseline median [ms] | new median [ms] | ratio (target <= 1.3) |",
                  "|---|---|---|---|---|"]
        for s, t in doc["timing"]["scenes"].items():
            lines.append(f"| {s} | {t['states']} | {t['old_median_ms']:.3f} | {t['new_median_ms']:.3f} "
                         f"| {t['ratio']:.2f} |")
    if "load_before" in doc:
        lines += ["", f"Load average (1, 5, 15 min) before {tuple(round(v, 2) for v in doc['load_before'])}, after "
                  f"{tuple(round(v, 2) for v in doc.get('load_after', ()))}: a 2-core machine shared with other jobs; "
                  "the episodes' results do not depend on it."]
    if "load_after_timing" in doc:
        before = tuple(round(v, 2) for v in doc.get("load_before_timing", ()))
        lines += ["", f"The timing's load average before {before}, after "
                  f"{tuple(round(v, 2) for v in doc['load_after_timing'])}."]
    lines += ["", "The layouts: two_minima (a graze mid-segment and a splat past the stop, h_bk = +1 mm), "
              "between_samples (a graze midway between two of the old 16 samples, and a splat past the stop), "
              "between_samples_deep (the same graze 1.23 cm below the margin: unsafe from the start, the robot must "
              "steer round it). Episodes: a start aimed at a random splat whose stopping segment clears the margin "
              "by 2-300 mm; nominal full acceleration at it, through it, or bang-bang.", "",
              "Repeat:", "", "    SPLATPILOT_DATA=/work/shared/data .venv/bin/python -m benchmarks.adversarial "
              + ("--quick " if args.quick else f"--episodes {args.episodes} ")
              + f"--steps {args.steps} --v-max {args.v_max} --sub {args.sub}"
              + (f" --baseline {args.baseline}" if args.baseline else ""), "",
              f"commit {doc['commit']}", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
