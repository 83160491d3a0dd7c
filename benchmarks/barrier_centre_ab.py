"""The barrier at a splat's centre, old vs new: is everything off the centres bitwise what it was,
and is evaluate as fast? (shared.safety.risk's centre convention; docs/design/maths.md.)

    python -m benchmarks.barrier_centre_ab --baseline REV [--rounds 4]

A git worktree of REV is the old side. Each side runs this file in its own interpreter
(PYTHONPATH = its tree, one numba thread), using only what both have (SafetyBarrier, BruteForceBarrier):

- `--side dump OUT.npz`: h, grad, H, rho_min, n_evaluated and the three error bounds of
  SafetyBarrier.evaluate, h_many, sample_h_many and risk_min, on a room of 20K splats and on
  indoor_500k, at 2,400 states each: 1,500 along trajectories (benchmarks.barrier_room.walk), 600
  scattered near surfaces, 300 inside splats (1e-3, 1e-6 and 3e-2 m from a centre, never at one);
  the brute force at every tenth room state. Old and new must agree to the bit.
- `--side speed`: evaluate's time per state on indoor_500k, 400 trajectory states and 100 inside
  splats, the fastest of 5 passes each; old and new alternate, `--rounds` times.

Writes docs/experiments/barrier/centre/latest.json (uptime load before and after: the machine is shared).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.barrier_room import room_map, states_near, walk
from benchmarks.provenance import RUN_COMMIT, machine
from benchmarks.results import archive_previous
from shared.maps.scenes import make_scene
from shared.safety.barrier import BruteForceBarrier, SafetyBarrier

ROOT = Path(__file__).resolve().parent.parent
DEST = ROOT / "docs" / "experiments" / "barrier" / "centre" / "latest.json"
KEYS = ("p50_us", "p99_us", "sum_ms", "inside_p50_us", "inside_sum_ms")


def _states(m, rng: np.random.Generator, n_walk: tuple[int, int], n_scatter: int, n_inside: int) -> np.ndarray:
    pts = [walk(m, *n_walk, seed=7)]
    if n_scatter:
        pts.append(states_near(m, n_scatter, seed=11))
    mu = np.asarray(m.means, float)[rng.choice(len(m), n_inside, replace=False)]
    d = rng.normal(size=(n_inside, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = np.resize(np.array([1e-3, 1e-6, 3e-2]), n_inside)[:, None]
    pts.append(mu + r * d)
    return np.vstack(pts)


def _maps():
    return {"room_20k": lambda: room_map(20000), "indoor_500k": lambda: make_scene("indoor_500k").map}


def side_dump(out_path: str) -> None:
    out = {}
    for name, make in _maps().items():
        m = make()
        pts = _states(m, np.random.default_rng(3), (10, 150), 600, 300)
        bar = SafetyBarrier(m, 0.75, 50.0, 0.15)
        vals = [bar.evaluate(p) for p in pts]
        out[name + "_h"] = np.array([v.h for v in vals])
        out[name + "_grad"] = np.array([v.grad for v in vals])
        out[name + "_hess"] = np.array([v.hess for v in vals])
        out[name + "_rest"] = np.array([[v.rho_min, v.n_evaluated, v.error_bound, v.grad_error_bound,
                                         v.hess_error_bound, v.n_derivs] for v in vals], dtype=np.float64)
        bar2 = SafetyBarrier(m, 0.75, 50.0, 0.15)
        out[name + "_h_many"] = bar2.h_many(pts)
        out[name + "_risk_min"] = bar2.risk_min(pts)
        t, f, _ = bar2.sample_tolerance(1e-4, 0.1)
        out[name + "_sample_h_many"] = bar2.sample_h_many(pts, t, f)
        if name == "room_20k":
            bf = BruteForceBarrier(m, 0.75, 50.0, 0.15)
            bv = [bf.evaluate(p) for p in pts[::10]]
            out["brute_h"] = np.array([v.h for v in bv])
            out["brute_grad"] = np.array([v.grad for v in bv])
            out["brute_hess"] = np.array([v.hess for v in bv])
        out[name + "_inside"] = np.array([(out[name + "_rest"][:, 0] <= -0.15).sum()], dtype=np.float64)
    np.savez(out_path, **out)


def side_speed() -> None:
    m = make_scene("indoor_500k").map
    bar = SafetyBarrier(m, 0.75, 50.0, 0.15)
    bar.warm_up()
    pts = _states(m, np.random.default_rng(2), (4, 100), 0, 100)
    walk_pts, inside = pts[:400], pts[400:]
    best = np.full(len(walk_pts), np.inf)
    best_in = np.full(len(inside), np.inf)
    for _ in range(5):
        for which, arr in ((best, walk_pts), (best_in, inside)):
            for i, p in enumerate(arr):
                t = time.perf_counter()
                bar.evaluate(p)
                which[i] = min(which[i], time.perf_counter() - t)
    print(json.dumps({"p50_us": float(np.median(best) * 1e6), "p99_us": float(np.percentile(best, 99) * 1e6),
                      "sum_ms": float(best.sum() * 1e3), "inside_p50_us": float(np.median(best_in) * 1e6),
                      "inside_sum_ms": float(best_in.sum() * 1e3)}))


def _run(root: Path, *args: str) -> str:
    env = dict(os.environ, PYTHONPATH=str(root), NUMBA_NUM_THREADS="1")
    r = subprocess.run([sys.executable, str(Path(__file__).resolve()), *args], cwd=root, env=env,
                       capture_output=True, text=True, timeout=1800)
    if r.returncode != 0:
        raise RuntimeError(f"side {args} in {root} failed:\n{r.stderr[-3000:]}")
    return r.stdout.strip().splitlines()[-1] if r.stdout.strip() else ""


def _load() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--baseline", default="HEAD")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--side", choices=("dump", "speed"))
    ap.add_argument("out", nargs="?")
    a = ap.parse_args(argv)
    if a.side == "dump":
        side_dump(a.out)
        return 0
    if a.side == "speed":
        side_speed()
        return 0
    load_before = _load()
    tmp = Path(tempfile.mkdtemp(prefix="barrier_centre_"))
    old_root = tmp / "baseline"
    subprocess.run(["git", "worktree", "add", "--detach", str(old_root), a.baseline], cwd=ROOT, check=True,
                   capture_output=True)
    try:
        sides = {"old": old_root, "new": ROOT}
        dumps = {}
        for s, root in sides.items():
            _run(root, "--side", "dump", str(tmp / f"{s}.npz"))
            dumps[s] = np.load(tmp / f"{s}.npz")
        diff = [k for k in dumps["old"].files
                if not np.array_equal(dumps["old"][k].view(np.uint64), dumps["new"][k].view(np.uint64))]
        speed: dict[str, list[dict]] = {"old": [], "new": []}
        for _ in range(a.rounds):
            for s, root in sides.items():
                speed[s].append(json.loads(_run(root, "--side", "speed")))
    finally:
        subprocess.run(["git", "worktree", "remove", "--force", str(old_root)], cwd=ROOT, capture_output=True)
    out: dict = {"commit": RUN_COMMIT, "machine": machine(), "baseline": a.baseline, "loadavg_before": load_before,
                 "arrays": dumps["old"].files, "arrays_not_bitwise": diff,
                 # the dumps' states with min rho <= -r_v (deep inside a splat), of 2,400 a map
                 "states_rho_min_le_minus_r_v": {k.removesuffix("_inside"): float(dumps["new"][k][0])
                                                 for k in dumps["new"].files if k.endswith("_inside")},
                 "speed": speed}
    for k in KEYS:
        o, n = [r[k] for r in speed["old"]], [r[k] for r in speed["new"]]
        out[f"{k}_new_over_old_medians"] = statistics.median(n) / statistics.median(o)
        print(f"{k}: old {[round(x, 1) for x in o]} new {[round(x, 1) for x in n]} "
              f"new/old of medians {out[f'{k}_new_over_old_medians']:.4f}")
    out["loadavg_after"] = _load()
    print("arrays not bitwise:", diff or "none", f"({len(dumps['old'].files)} arrays)")
    print(f"loadavg before: {load_before}; after: {out['loadavg_after']}")
    DEST.parent.mkdir(parents=True, exist_ok=True)
    archive_previous(DEST)
    DEST.write_text(json.dumps(out, indent=2))
    print(f"wrote {DEST}")
    return 0 if not diff else 1


if __name__ == "__main__":
    raise SystemExit(main())
