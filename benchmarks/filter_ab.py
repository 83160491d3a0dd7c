"""The default filter step, old vs new: the same decisions, and how long a step takes (issue 31: the
Python part of the filter step near surfaces).

    python -m benchmarks.filter_ab --baseline REV [--quick] [--rounds 2] [--out PATH]

For each scene (indoor_500k and the donut; --quick: indoor_500k alone) and model (the double
integrator, the drone, the unicycle), benchmarks/filter_ab_side.py drives closed loops along the
legs of benchmarks.barrier --indoor (4 legs x 100 ticks) once with the code of `--baseline` (a git
worktree) and once with this tree, alternately, `--rounds` times, each in its own interpreter.
Every tick's decision (u, status, mode, rows, h_bk, samples, shield, QP multipliers) is compared
exactly: the closed loops are the same only if every decision is bitwise the same. Step times are
CPU time of the thread (time.thread_time), p50 / p99 over the rounds. Writes
docs/experiments/filter_ab/latest.json (quick/latest.json with --quick; or --out) and prints a table.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.provenance import ROOT, RUN_COMMIT, loadavg, machine
from benchmarks.results import archive_previous, latest

MODELS = ["double_integrator", "drone", "unicycle"]


def _side(root: Path, scene: str, legs: int, steps: int) -> dict[str, Any]:
    env = dict(os.environ, PYTHONPATH=str(root), NUMBA_NUM_THREADS="1")
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "filter_ab_side.py"), scene, str(legs), str(steps),
                        *MODELS], cwd=root, env=env, capture_output=True, text=True, timeout=3600)
    if r.returncode != 0:
        raise RuntimeError(f"filter_ab_side in {root} failed:\n{r.stderr[-3000:]}")
    out: dict[str, Any] = json.loads(r.stdout.strip().splitlines()[-1])
    if not out["shared"].startswith(str(root)):
        raise RuntimeError(f"filter_ab_side in {root} imported {out['shared']}")
    return out


def first_difference(old: list[dict[str, Any]], new: list[dict[str, Any]]) -> tuple[int, list[str]] | None:
    """The first tick whose decision differs, with the fields that differ; None when all are the same."""
    for i, (a, b) in enumerate(zip(old, new, strict=True)):
        if a != b:
            return i, [k for k in a if a[k] != b.get(k)]
    return None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--baseline", required=True, help="the old side (a git revision)")
    ap.add_argument("--quick", action="store_true", help="indoor_500k alone")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--legs", type=int, default=4)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--out", type=Path, default=None, help="the JSON (default docs/experiments/filter_ab/...)")
    a = ap.parse_args(argv)
    scenes = ["indoor_500k"] if a.quick else ["indoor_500k", "donut"]
    load_before = loadavg()
    tmp = Path(tempfile.mkdtemp(prefix="filter_ab_"))
    old_root = tmp / "baseline"
    subprocess.run(["git", "worktree", "add", "--detach", str(old_root), a.baseline], cwd=ROOT, check=True,
                   capture_output=True)
    rows = []
    try:
        for scene in scenes:
            runs: dict[str, list[dict[str, Any]]] = {"old": [], "new": []}
            for _ in range(a.rounds):
                for side, root in (("old", old_root), ("new", ROOT)):
                    runs[side].append(_side(root, scene, a.legs, a.steps))
            for model in MODELS:
                row: dict[str, Any] = {"scene": scene, "model": model}
                for side in ("old", "new"):
                    st = [t for r in runs[side] for t in r["models"][model]["step_ms"]]
                    row[side] = {"step_ms_p50": float(np.percentile(st, 50)),
                                 "step_ms_p99": float(np.percentile(st, 99))}
                old_d, new_d = (runs[s][0]["models"][model]["decisions"] for s in ("old", "new"))
                diff = first_difference(old_d, new_d)
                row["ticks"] = len(old_d)
                row["decisions_identical"] = diff is None
                row["first_difference"] = None if diff is None else {"tick": diff[0], "fields": diff[1]}
                row["p50_new_over_old"] = row["new"]["step_ms_p50"] / row["old"]["step_ms_p50"]
                row["p99_new_over_old"] = row["new"]["step_ms_p99"] / row["old"]["step_ms_p99"]
                rows.append(row)
    finally:
        subprocess.run(["git", "worktree", "remove", "--force", str(old_root)], cwd=ROOT, capture_output=True)
    out = {"machine": f"{machine()}, 1 thread", "commit": RUN_COMMIT, "baseline": a.baseline, "quick": a.quick,
           "rounds": a.rounds, "legs": a.legs, "steps": a.steps, "loadavg_before": load_before,
           "loadavg_after": loadavg(), "clock": "time.thread_time (CPU time of the thread)", "rows": rows}
    dest = a.out if a.out is not None else latest("filter_ab", quick=a.quick)
    if a.out is None:
        archive_previous(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    dest.write_text(json.dumps(out, indent=2))
    print("| scene | model | ticks | decisions identical | step ms p50 / p99, old | new | new/old p50, p99 |")
    print("|" + "---|" * 7)
    for r in rows:
        o, n = r["old"], r["new"]
        same = "yes" if r["decisions_identical"] else f"no (tick {r['first_difference']['tick']})"
        print(f"| {r['scene']} | {r['model']} | {r['ticks']} | {same} | {o['step_ms_p50']:.3f} / "
              f"{o['step_ms_p99']:.3f} | {n['step_ms_p50']:.3f} / {n['step_ms_p99']:.3f} | "
              f"{r['p50_new_over_old']:.2f}, {r['p99_new_over_old']:.2f} |")
    print(f"loadavg before: {load_before}; after: {out['loadavg_after']}")
    print(f"wrote {dest}")
    return 0 if all(r["decisions_identical"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
