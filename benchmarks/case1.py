"""Case I (paper Table I): double-integrator safety filters on the four stand-in scenes.

    python -m benchmarks.case1 [--quick] [--scenes stonehenge ...] [--trajectories 100]

Per scene: antipodal start/goal pairs (shared.maps.scenes.antipodal_pairs; on the indoor
stand-ins, INDOOR_SCENES, the circle is centred in a doorway: room 0 to room 1), x = [p, v] from
rest, explicit Euler (dt = 0.05 s, up to 500 steps), SAFER-Splat's PD nominal controller
(shared.safety.nominal.pd_double_integrator with kp = 5, kd = 1, |v_des| <= 1 m/s,
|u_des| <= 2 m/s^2), robot radius 0.15 m. Methods: AV@R eps = 0.75 and 0.90 (fast
certified barrier) with the braking-distance barrier, AV@R eps = 0.75 with the paper's
HOCBF (same barrier, same margin: the comparison isolates the row), AV@R eps = 0.75 with the
brute-force barrier, and the SAFER-Splat baseline. The slow methods run on an evenly spread subset of the same pairs (stated in
the table). Ground truth: shared.safety.contact.GroundTruthContact on the 1-sigma ellipsoids.
See docs/experiments/case1/README.md for every definition.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from benchmarks.provenance import RUN_COMMIT, machine
from benchmarks.results import EXPERIMENTS, archive_previous, stem_path

from shared.safety.cbf import sampled_data_margin
from shared.safety.contact import GroundTruthContact
from shared.safety.risk import avar_coeff
from shared.safety.risk_tight import level_set_map
from shared.params import Params
from shared.maps.scenes import antipodal_pairs, make_scene

try:
    from shared.safety.nominal import pd_double_integrator
except ImportError:  # pragma: no cover - same formula, before shared/safety/nominal.py existed
    def pd_double_integrator(x, goal, params, goal_velocity=None):
        p, v = x[0:3], x[3:6]
        v_des = np.clip(params.kp * (np.asarray(goal) - p), -params.v_max, params.v_max) - v
        return np.clip(params.kd * (v_des - v), -params.u_max_accel, params.u_max_accel)

SCENES = ("stonehenge", "statues", "flightgate", "adirondacks", "donut")
# the robot inside a scan (shared.maps.scenes.indoor): pairs from room 0 to room 1 through a doorway
INDOOR_SCENES = ("indoor_100k", "indoor_500k", "indoor_2m")
ROOT = Path(__file__).resolve().parent.parent
R_ROBOT = 0.15  # [m]
V_MAX = 1.0  # [m/s]
U_MAX = 2.0  # [m/s^2]
DT = 0.05  # [s]
GOAL_TOL = 0.3  # [m] goal reached: min_t |p_t - g| <= GOAL_TOL
REST_SPEED = 0.05  # [m/s] a run ends early once within GOAL_TOL of the goal and slower than this


@dataclass(frozen=True)
class Config:
    scenes: tuple[str, ...] = SCENES
    trajectories: int = 100
    slow_trajectories: int = 10  # SAFER-Splat and brute-force AV@R
    steps: int = 500
    seed: int = 0
    methods: tuple[str, ...] = ("avar_0.75", "avar_0.75_hocbf", "avar_0.75_backup", "planned_0.75", "planned_0.90",
                                "avar_bruteforce", "safersplat")
    out_stem: str = "case1"


class Progress:
    """One line on stderr, rewritten with \\r."""

    def __init__(self, label: str, total: int) -> None:
        self.label, self.total, self.t0, self.done = label, max(total, 1), time.perf_counter(), 0

    def update(self, done: int, extra: str = "") -> None:
        self.done = done
        frac = done / self.total
        bar = "#" * int(24 * frac) + "-" * (24 - int(24 * frac))
        el = time.perf_counter() - self.t0
        eta = el / frac - el if frac > 0 else float("nan")
        sys.stderr.write(f"\r{self.label:<34} [{bar}] {done}/{self.total} {el:6.0f}s eta {eta:5.0f}s {extra:<24}")
        sys.stderr.flush()

    def close(self) -> None:
        sys.stderr.write("\n")
        sys.stderr.flush()


# key -> (method as in the JSON, eps, safety row form, brute-force barrier)
METHODS = {
    "avar_0.75": ("avar", 0.75, "braking", False),
    "avar_0.90": ("avar", 0.90, "braking", False),
    "avar_0.75_hocbf": ("avar", 0.75, "hocbf", False),
    "avar_0.90_hocbf": ("avar", 0.90, "hocbf", False),
    "avar_0.75_backup": ("avar", 0.75, "backup", False),
    "avar_0.90_backup": ("avar", 0.90, "backup", False),
    "avar_bruteforce": ("avar_bruteforce", 0.75, "braking", True),
    "safersplat": ("safer_splat", None, None, False),
    # the planner's route, the path tracker as the nominal, the default (backup) filter
    "planned_0.75": ("avar_planned", 0.75, "backup", False),
    "planned_0.90": ("avar_planned", 0.90, "backup", False),
    # the same on the opacity-aware form (issue 31 item 5): a splat is its density level set at
    # tau = exp(-c_eps^2 / 2); judged against the ground truth of that meaning (the level sets)
    "planned_0.75_opacity": ("avar_planned_opacity", 0.75, "backup", False),
}
SLOW = ("avar_bruteforce", "safersplat")
PLANNED = ("planned_0.75", "planned_0.90", "planned_0.75_opacity")
OPACITY = ("planned_0.75_opacity",)


def opacity_tau(eps: float) -> float:
    """The level at which an opaque splat's level set is today's AV@R ellipsoid E_c."""
    return float(np.exp(-avar_coeff(eps) ** 2 / 2.0))
DONUT_HEIGHT_FRACTIONS = (0.3, 0.5, 0.7)  # pairs around the donut at these fractions of its height


def avar_params() -> Params:
    """Params for every AV@R row: the benchmark's robot and PD, and a sampled-data margin.

    At dt = 0.05 s with |u_i| <= 2 m/s^2 one held input changes |v|^2/(2 a) by up to 7.5 mm
    more than the continuous-time row sees; shared.safety.cbf.sampled_data_margin turns that into
    the margin (3 cm) added to the services' 1 cm. The same margin for both row forms.
    """
    base = Params()
    margin = base.h_margin + sampled_data_margin(DT, U_MAX, base.a_max)
    return base.updated(r_v=R_ROBOT, v_max=V_MAX, u_max_accel=U_MAX, kp=5.0, kd=1.0, h_margin=margin)


def make_method(key: str, smap, params: Params):
    """-> (object with .step(x, u_ref) -> FilterResult, row of the METHODS table)."""
    if key not in METHODS:
        raise ValueError(f"method: unknown {key!r}; expected one of {sorted(METHODS)}")
    method, eps, form, brute = METHODS[key]
    if method == "safer_splat":
        from shared.safety.safersplat import SaferSplatFilter
        return SaferSplatFilter(smap, R_ROBOT, a=5.0, b=1.0), METHODS[key]
    from shared.safety.barrier import BruteForceBarrier, SafetyBarrier
    from shared.safety.dynamics import DoubleIntegrator3D
    from shared.safety.filter import SafetyFilter
    prm = params.updated(eps=eps, safety_form=form)
    barrier = (BruteForceBarrier(smap, eps, prm.beta, prm.r_v) if brute
               else SafetyBarrier(smap, eps, prm.beta, prm.r_v, prm.barrier_tol))
    return SafetyFilter(DoubleIntegrator3D(), barrier, prm), METHODS[key]


def run_trajectory(filt, start: np.ndarray, goal: np.ndarray, params: Params, steps: int, check=None,
                   tracker=None):
    """Euler-integrated closed loop. Returns positions [T+1, 3], step_ms [T], dev [T], statuses,
    and the largest relative |h_fast - h| over the visited states when `check` (a fast
    barrier) is given. With a `tracker` (shared.planning.tracker.PathTracker) the nominal
    input follows its plan instead of the PD to the goal."""
    from shared.safety.dynamics import DoubleIntegrator3D

    filt.reset()  # each run from a cold filter: results do not depend on the order of runs
    model = DoubleIntegrator3D()
    x = np.concatenate([start, np.zeros(3)])
    pos = [x[:3].copy()]
    step_ms, dev, statuses, rel_err = [], [], {}, 0.0
    for _ in range(steps):
        u_des = tracker.step(model, x).u_ref if tracker is not None else pd_double_integrator(x, goal, params)
        # the tick the input is held: the backup form's shield predicts the next state with it
        res = filt.step(x, u_des, dt=DT)
        if check is not None:
            h_fast = check.evaluate(x[:3]).h
            rel_err = max(rel_err, abs(h_fast - res.h) / max(abs(res.h), 1e-300))
        step_ms.append(res.step_ms)
        dev.append(float(np.linalg.norm(res.u - u_des)))
        statuses[res.status] = statuses.get(res.status, 0) + 1
        x = np.concatenate([x[:3] + DT * x[3:], x[3:] + DT * res.u])  # explicit Euler
        pos.append(x[:3].copy())
        if np.linalg.norm(x[:3] - goal) <= GOAL_TOL and np.linalg.norm(x[3:]) < REST_SPEED:
            break
    return np.array(pos), np.array(step_ms), np.array(dev), statuses, rel_err


def subset(n_all: int, k: int) -> np.ndarray:
    """k indices spread evenly over 0..n_all-1."""
    k = min(k, n_all)
    return np.unique(np.round(np.linspace(0, n_all - 1, k)).astype(int))


def scene_pairs(scene, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Start/goal pairs: antipodal on the scene's circle; for the donut (no ground), the same
    circle at several heights through the object (DONUT_HEIGHT_FRACTIONS of its z extent)."""
    if scene.name != "donut":
        return antipodal_pairs(scene, n, seed=seed)
    import dataclasses
    z = scene.map.means[:, 2]
    lo, hi = float(np.percentile(z, 2)), float(np.percentile(z, 98))
    parts = [antipodal_pairs(dataclasses.replace(scene, fly_height=lo + f * (hi - lo)),
                             -(-n // len(DONUT_HEIGHT_FRACTIONS)), seed=seed + k)
             for k, f in enumerate(DONUT_HEIGHT_FRACTIONS)]
    starts = np.concatenate([p[0] for p in parts])[:n]
    goals = np.concatenate([p[1] for p in parts])[:n]
    return starts, goals


def run_scene(name: str, cfg: Config) -> list[dict]:
    scene = make_scene(name, seed=cfg.seed)
    smap = scene.map
    params = avar_params()
    contact = GroundTruthContact(smap, R_ROBOT)
    starts, goals = scene_pairs(scene, cfg.trajectories, cfg.seed)
    rows = []
    for key in cfg.methods:
        fmap, judge = smap, contact
        if key in OPACITY:  # the filter and planner on the form's map, judged by its level sets
            tau = opacity_tau(METHODS[key][1])
            fmap = level_set_map(smap, tau, METHODS[key][1])
            judge = GroundTruthContact(level_set_map(smap, tau), R_ROBOT)
        filt, (method, eps, form, brute) = make_method(key, fmap, params)
        planner = None
        if key in PLANNED:
            from shared.planning.path import Planner
            planner = Planner(fmap, filt.params, filt.barrier)
        check = None
        if brute:  # h_s of the fast barrier against brute force at every visited state
            from shared.safety.barrier import SafetyBarrier
            check = SafetyBarrier(smap, eps, params.beta, params.r_v, params.barrier_tol)
        idx = subset(cfg.trajectories, cfg.slow_trajectories if key in SLOW else cfg.trajectories)
        bar = Progress(f"{name} {key}", len(idx))
        all_ms, devs, safe, reached, min_clear, statuses, rel_err = [], [], 0, 0, np.inf, {}, 0.0
        progress, no_path, plan_ms, grid_ms, reached_with_path = [], [], [], [], 0
        for j, i in enumerate(idx):
            tracker = None
            if planner is not None:
                from shared.planning.tracker import PathTracker
                plan = planner.plan(starts[i], goals[i])
                plan_ms.append(plan.plan_ms)
                if plan.grid_ms:
                    grid_ms.append(plan.grid_ms)
                if not plan.ok:  # reported; the robot stays where it is (it is not sent anywhere)
                    no_path.append({"pair": int(i), "reason": plan.reason, "detail": plan.detail})
                    safe += 1
                    progress.append(0.0)
                    bar.update(j + 1, "no path")
                    continue
                tracker = PathTracker(plan, filt.params)
            pos, ms, dev, st, err = run_trajectory(filt, starts[i], goals[i], params, cfg.steps, check, tracker)
            clear, _ = judge.clearance_batch(pos)
            safe += bool((clear >= 0.0).all())
            got = bool(np.linalg.norm(pos - goals[i], axis=1).min() <= GOAL_TOL)
            reached += got
            reached_with_path += got
            d0 = float(np.linalg.norm(goals[i] - starts[i]))
            progress.append(1.0 - float(np.linalg.norm(pos - goals[i], axis=1).min()) / d0)
            min_clear = min(min_clear, float(clear.min()))
            rel_err = max(rel_err, err)
            all_ms.append(ms)
            devs.append(dev)
            for k, v in st.items():
                statuses[k] = statuses.get(k, 0) + v
            bar.update(j + 1, f"{np.median(ms):.1f} ms/step")
        bar.close()
        ms = np.concatenate(all_ms) if all_ms else np.full(1, np.nan)
        with_path = len(idx) - len(no_path)
        row = {
            "scene": name, "n_splats": len(fmap), "method": method, "eps": eps, "key": key,
            "ground_truth": "1-sigma ellipsoids" if key not in OPACITY else f"opacity level sets, tau {tau:.3f}",
            "cbf": form, "h_margin": params.h_margin if eps else None,
            "trajectories": int(len(idx)), "trajectory_indices": idx.tolist(),
            "safe_rate": safe / len(idx), "goal_rate": reached / len(idx),
            "goal_rate_with_path": reached_with_path / with_path if with_path else None,
            "progress": float(np.mean(progress)), "no_path_pairs": no_path,
            "step_ms_median": float(np.median(ms)), "step_ms_p90": float(np.percentile(ms, 90)),
            "min_dist": min_clear,
            "control_dev": float(np.concatenate(devs).mean()) if devs else None,
            "steps": int(ms.size), "statuses": statuses,
        }
        if planner is not None:
            row["plan_ms_median"] = float(np.median(plan_ms)) if plan_ms else None
            row["grid_build_ms"] = grid_ms
        if brute:
            row["h_rel_err_fast_vs_bruteforce"] = rel_err
        rows.append(row)
    return rows


def table(rows: list[dict]) -> str:
    head = ("| scene | splats | method | eps | row | traj | safe | goal | progress | no path | step ms (median / p90) "
            "| plan ms | min dist [m] | control dev |\n"
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n")
    body = ""
    for r in rows:
        eps = "" if r["eps"] is None else f"{r['eps']:.2f}"
        goal = f"{100 * r['goal_rate']:.0f}%"
        if r.get("no_path_pairs"):
            goal += f" ({100 * r['goal_rate_with_path']:.0f}% of those with a path)" if r["goal_rate_with_path"] is not None else ""
        prog = f"{r['progress']:.2f}" if "progress" in r else ""
        plan = f"{r['plan_ms_median']:.0f}" if r.get("plan_ms_median") is not None else ""
        dev = f"{r['control_dev']:.3f}" if r.get("control_dev") is not None else ""
        body += (f"| {r['scene']} | {r['n_splats']} | {r['method']} | {eps} | {r.get('cbf') or ''} | {r['trajectories']} | "
                 f"{100 * r['safe_rate']:.0f}% | {goal} | {prog} | {len(r.get('no_path_pairs') or [])} | "
                 f"{r['step_ms_median']:.2f} / {r['step_ms_p90']:.2f} | {plan} | {r['min_dist']:.3f} | {dev} |\n")
    return head + body


def targets(rows: list[dict]) -> str:
    """The issue's targets, read off the rows (AV@R eps = 0.75 with the braking row)."""
    def pick(method, scene=None, cbf="braking"):
        return [r for r in rows if r["method"] == method and (scene is None or r["scene"] == scene)
                and (method == "safer_splat" or (r["eps"] == 0.75 and r.get("cbf") == cbf))]
    lines = []
    fast = sorted(pick("avar"), key=lambda r: r["n_splats"])
    if fast:
        lo, hi = fast[0], fast[-1]
        lines.append(f"- AV@R step median at {hi['n_splats']} splats: {hi['step_ms_median']:.3f} ms (target <= 0.5); "
                     f"{hi['n_splats']}/{lo['n_splats']} ratio {hi['step_ms_median'] / lo['step_ms_median']:.2f} "
                     f"(target <= 1.3)")
        for r in fast:
            base = pick("safer_splat", r["scene"])
            if base:
                lines.append(f"- {r['scene']}: SAFER-Splat / AV@R step median = "
                             f"{base[0]['step_ms_median'] / r['step_ms_median']:.0f}x (target >= 1000)")
    for r in (r for r in rows if r["method"] == "avar_planned"):
        gw = r["goal_rate_with_path"]
        lines.append(f"- {r['scene']} planned eps {r['eps']:.2f}: safe {100 * r['safe_rate']:.0f}% (target 100%), "
                     f"goal {'n/a' if gw is None else f'{100 * gw:.0f}%'} of {r['trajectories'] - len(r['no_path_pairs'])} "
                     f"pairs with a path (target >= 95%), plan median {r['plan_ms_median']:.0f} ms "
                     f"(target <= 100 ms at 500K), step median {r['step_ms_median']:.3f} ms (target <= 0.5 ms at 500K)")
    errs = [r["h_rel_err_fast_vs_bruteforce"] for r in rows if "h_rel_err_fast_vs_bruteforce" in r]
    if errs:
        lines.append(f"- h_s fast vs brute force along the trajectories: max relative difference {max(errs):.1e} "
                     f"(target <= 1e-9)")
    return "\n".join(lines) + "\n"


def write(doc: dict, out_stem: str) -> str:
    dest = stem_path(EXPERIMENTS / "case1", "case1", out_stem)
    archive_previous(dest)
    dest.write_text(json.dumps(doc, indent=1))
    md = table(doc["rows"]) + "\n" + targets(doc["rows"])
    dest.with_suffix(".md").write_text(
        f"# Case I results ({out_stem})\n\nmachine: {doc['machine']}  \ncommit: {doc['commit']}\n\n{md}")
    return md


def main(cfg: Config) -> list[dict]:
    rows = []
    for name in cfg.scenes:
        rows.extend(run_scene(name, cfg))
    doc = {"machine": machine(), "commit": RUN_COMMIT, "config": cfg.__dict__ | {"scenes": list(cfg.scenes),
                                                                               "methods": list(cfg.methods)},
           "setup": {"r_robot": R_ROBOT, "v_max": V_MAX, "u_max": U_MAX, "dt": DT, "goal_tol": GOAL_TOL,
                     "avar_h_margin": avar_params().h_margin},
           "rows": rows}
    print(write(doc, cfg.out_stem))
    return rows


def merge(parts: list[str], out_stem: str) -> list[dict]:
    """Join the JSON of runs made in parallel (one process per core, scenes split) into one."""
    docs = [json.loads(Path(p).read_text()) for p in parts]
    commits = {d["commit"] for d in docs}
    if len(commits) != 1:
        raise ValueError(f"merge: parts come from different commits {sorted(commits)}")
    order = {s: i for i, s in enumerate(SCENES + INDOOR_SCENES)}
    rows = sorted((r for d in docs for r in d["rows"]), key=lambda r: order.get(r["scene"], len(order)))
    doc = {"machine": docs[0]["machine"], "commit": commits.pop(), "parts": [d["config"] for d in docs],
           "setup": docs[0]["setup"], "rows": rows}
    print(write(doc, out_stem))
    return rows


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smoke run (< 2 min): stonehenge, few short runs")
    ap.add_argument("--scenes", nargs="+", default=None,
                    help=f"scenes (default {' '.join(SCENES)}; any name of shared.maps.scenes, e.g. the indoor "
                         f"stand-ins {' '.join(INDOOR_SCENES)}; 'indoor' for those three)")
    ap.add_argument("--trajectories", type=int, default=100)
    ap.add_argument("--slow-trajectories", type=int, default=10,
                    help="subset size for SAFER-Splat and brute-force AV@R")
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--methods", nargs="+", choices=sorted(METHODS), default=None)
    ap.add_argument("--out-stem", default=None,
                    help="results file under docs/experiments/case1: case1 latest.json, case1_quick "
                    "quick/latest.json, any other named/<STEM>.json (default case1)")
    ap.add_argument("--merge", nargs="+", metavar="JSON", default=None,
                    help="join the results of parallel runs (e.g. scenes split over cores) into --out-stem")
    a = ap.parse_args()
    if a.scenes:
        a.scenes = [n for s in a.scenes for n in (INDOOR_SCENES if s == "indoor" else (s,))]
    if a.merge:
        merge(a.merge, a.out_stem or "case1")
        sys.exit(0)
    if a.quick:
        cfg = Config(scenes=tuple(a.scenes or ("stonehenge",)), trajectories=4, slow_trajectories=1,
                     steps=min(a.steps, 300), out_stem=a.out_stem or "case1_quick")
    else:
        cfg = Config(scenes=tuple(a.scenes or SCENES), trajectories=a.trajectories,
                     slow_trajectories=a.slow_trajectories, steps=a.steps, out_stem=a.out_stem or "case1")
    if a.methods:
        cfg = Config(**(cfg.__dict__ | {"methods": tuple(a.methods)}))
    main(cfg)
