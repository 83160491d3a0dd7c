"""`splatpilot navigate`: the library loop in-process (plan, track, filter), no services.

    splatpilot navigate --scene stonehenge --start -5,0,1 --goal 5,0,1 --out run.json
    splatpilot navigate --ply scan.ply --scale 20 --translate 0,0,0 --start ... --goal ...

Writes a JSON with `reached`, `positions` [T, 3], `velocities`, `status_counts`, `t_goal_s`,
`step_ms_median`, `plan_ms` and more (shared.planning.navigate.NavigationResult.to_json), plus
the ground-truth clearance to the 1-sigma ellipsoids at every tick. Exit 0 when the goal is
reached without contact, 1 when not, 2 on bad input.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from services.cli.floater_warn import warn_floaters
from shared.safety.dynamics import MODELS, make_model


class UsageError(ValueError):
    pass


def parse_xyz(text: str, what: str) -> np.ndarray:
    parts = text.split(",")
    try:
        v = np.array([float(p) for p in parts])
    except ValueError:
        raise UsageError(f"{what}: expected X,Y,Z (three numbers separated by commas), got {text!r}") from None
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise UsageError(f"{what}: expected X,Y,Z (three finite numbers), got {text!r}")
    return v


def parse_sets(assignments: list[str]) -> dict[str, object]:
    out: dict[str, object] = {}
    for a in assignments:
        name, sep, value = a.partition("=")
        if not sep:
            raise UsageError(f"--set: expected NAME=VALUE, got {a!r}")
        try:
            out[name] = json.loads(value)
        except json.JSONDecodeError:
            out[name] = value
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--scene", help="a built-in scene (splatpilot scene generate lists them)")
    src.add_argument("--ply", help="a 3DGS PLY file")
    p.add_argument("--scale", type=float, default=1.0, help="PLY scale to metres (applied first)")
    p.add_argument("--translate", default="0,0,0", help="PLY translation X,Y,Z after scaling [m]")
    p.add_argument("--min-opacity", type=float, default=0.0,
                   help="drop splats below this opacity (default 0: every splat is an obstacle; dropping them is "
                        "a safety decision: `splatpilot scene inspect` suggests a value)")
    p.add_argument("--opacity-level", type=float, default=None, metavar="TAU",
                   help="the opacity-aware risk (docs/design/maths.md): a splat is an obstacle only where its density "
                        "alpha exp(-d^2/2) exceeds TAU in (0, 1), and contacts are judged against those level sets; "
                        "default: off, every splat counts with the linearised AV@R risk")
    p.add_argument("--start", required=True, help="start position X,Y,Z [m]")
    p.add_argument("--goal", required=True, help="goal position X,Y,Z [m]")
    p.add_argument("--model", default="double_integrator", choices=tuple(MODELS),
                   help="the robot model (shared.safety.dynamics.MODELS)")
    p.add_argument("--out", help="write the result JSON here")
    p.add_argument("--duration", type=float, default=60.0, help="give up after this many seconds of flight")
    p.add_argument("--goal-tol", type=float, default=0.3, help="reached within this distance [m]")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="NAME=VALUE",
                   help="a parameter of shared.params (repeatable), e.g. --set eps=0.9")


def run(a: argparse.Namespace) -> int:
    from shared.maps.ply import read_ply
    from shared.maps.scenes import make_scene
    from shared.params import Params
    from shared.planning.navigate import navigate
    from shared.safety.contact import GroundTruthContact
    from shared.safety.risk_tight import level_set_map

    start = parse_xyz(a.start, "--start")
    goal = parse_xyz(a.goal, "--goal")
    if not (a.duration > 0 and math.isfinite(a.duration)):
        raise UsageError(f"--duration: expected a positive number of seconds, got {a.duration}")
    prm = Params().updated(**parse_sets(a.sets))
    if not 0.0 <= a.min_opacity < 1.0:
        raise UsageError(f"--min-opacity: expected a value in [0, 1), got {a.min_opacity}")
    tau = a.opacity_level
    if tau is not None and not 0.0 < tau < 1.0:
        raise UsageError(f"--opacity-level: expected a density level in (0, 1), got {tau}")
    t0 = time.perf_counter()
    if a.scene:
        scene = make_scene(a.scene)
        splat_map, height = scene.map, scene.fly_height
    else:
        if not (a.scale > 0 and math.isfinite(a.scale)):
            raise UsageError(f"--scale: expected a positive number, got {a.scale}")
        splat_map = read_ply(a.ply, scale=a.scale, translation=parse_xyz(a.translate, "--translate"))
        height = float(start[2])
    splat_map = splat_map.filter_opacity(a.min_opacity)
    if len(splat_map) == 0:
        raise UsageError(f"--min-opacity {a.min_opacity:g}: no splat is left")
    # the opacity-aware form: the barrier runs on the level-set map built for this eps (its own linearised risk is
    # the form's), and its ground truth is the level sets themselves
    truth = splat_map if tau is None else level_set_map(splat_map, tau)
    if tau is not None:
        splat_map = level_set_map(splat_map, tau, prm.eps)
        if len(splat_map) == 0:
            raise UsageError(f"--opacity-level {tau:g}: no splat is denser than that level")
    load_s = time.perf_counter() - t0
    model = make_model(a.model, height=height)  # a planar model moves in the plane z = height; 3D ones ignore it
    lo, hi = splat_map.bounds()
    print(f"navigate: {len(splat_map)} splats, bounds {np.round(lo, 2).tolist()} .. {np.round(hi, 2).tolist()} "
          f"(loaded in {load_s:.1f} s); {a.model} from {start.tolist()} to {goal.tolist()}", file=sys.stderr)
    warnings = warn_floaters(splat_map, {"start": start, "goal": goal}, prm)
    res = navigate(splat_map, start, goal, model, prm, duration_s=a.duration, goal_tol=a.goal_tol)
    contact = GroundTruthContact(truth, prm.r_v)
    clear = np.array([contact.clearance(p)[0] for p in res.positions])
    out = res.to_json()
    out.update({
        "source": a.scene or a.ply, "model": a.model, "start": start.tolist(), "goal": goal.tolist(),
        "n_splats": len(splat_map), "min_clearance_m": float(clear.min()), "contacts": int((clear < 0).sum()),
        "params": prm.as_dict(), "min_opacity": a.min_opacity, "warnings": warnings,
        "risk_form": "linear" if tau is None else "opacity", "opacity_level": tau,
    })
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(out))
    plan_ms = ", ".join(f"{t:.0f}" for t in res.plan_ms)
    if res.reached:
        print(f"navigate: reached the goal in {res.t_goal_s:.1f} s; min h_s {res.h_s.min():.3f} m, min clearance "
              f"{clear.min():.3f} m, filter step median {out['step_ms_median']:.3f} ms, plan {plan_ms} ms "
              f"(grid {res.grid_ms:.0f} ms), {res.replans} replans")
    else:
        print(f"navigate: did NOT reach the goal: {res.reason}: {res.detail} (progress {res.progress:.2f})")
    if a.out:
        print(f"navigate: result {a.out}")
    return 0 if res.reached and out["contacts"] == 0 else 1
