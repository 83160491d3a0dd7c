"""Issue 34: the perception rows on scenes drawn at random (shared.maps.scenes.random_perception).

    python -m benchmarks.random_perception [--quick] [--families procedural donut] [--models drone unicycle]
        [--seeds N] [--stem STEM] [--merge STEM ...] [--mask-cost]

Every case (family, seed) runs benchmarks.case23.run for each model's two rows, perception off and soft, with the
Fisher directions, the default mask (Params: beta1 0.9 m, beta2 0) and the stall release; both rows are scored on
one common set (benchmarks.case23.decisive_for: the splats deciding h_s within the stopping envelope along the
route planned from the start on the prior, shared.perception.relevance). A row of the result, per (family, model,
seed): payoff_ratio = decisive payoff ahead soft / off (each route point scored on the belief the robot had
when it got there; payoff_ratio_final on the final belief, the first run's), time_ratio = t_goal soft / off
(both reached), collisions, reached, deadlock (of the soft row; the off row's beside them), today's
task_unc_reduction ratio beside it.

The seeds are fixed here (SEEDS) and the predictions (PREDICTIONS) were written before the first run
(docs/experiments/random_perception/README.md). Outputs: docs/experiments/random_perception/latest.json
({"rows": [...], "summary": {...}, "episodes": [...]}), named/<stem>.json for a part (--stem), quick/latest.json
for --quick (the CI smoke run: 2 procedural seeds, the drone, 60 ticks).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace

import numpy as np
import torch

from benchmarks.case23 import DT, EXPERIMENTS, MASK_AHEAD_M, VIEW, Config, Setup, decisive_for, run
from benchmarks.provenance import RUN_COMMIT, machine
from benchmarks.results import EXPERIMENTS as RESULTS
from benchmarks.results import archive_previous, stem_path
from shared.maps.scenes import KIND_GROUND, make_scene
from shared.maps.scenes.random_perception import FAMILIES, random_case, workspace_pad
from shared.maps.splatmap import SplatMap
from shared.params import Params
from shared.perception.belief import MapBelief
from shared.perception.eig import info_directions, risk_mask
from shared.perception.relevance import route_samples
from shared.safety.barrier import SafetyBarrier
from shared.safety.spatial_index import SpatialIndex

NAME = "random_perception"
# fixed before the first run (issue 34: >= 30 seeds per family)
SEEDS: dict[str, tuple[int, ...]] = {"procedural": tuple(range(30)), "donut": tuple(range(30))}
# the unicycle's soft row: w = 0.2, chosen on TUNE_SEEDS (named/tune_unicycle*.json) before the second full run
# (the first ran w = 0.1)
ROWS = {"drone": ("drone_off", "drone_soft"), "unicycle": ("uni_off", "uni_soft_w0.2")}
V0 = {"procedural": 0.1 ** 2, "donut": 0.05 ** 2}  # the prior pos_var [m^2] (donut: as donut_pass)
MAX_STEPS = {"procedural": 600, "donut": 800}  # 30 s / 40 s at dt = 0.05
# written before the first run (the medians over each model's 60 cases)
PREDICTIONS = {
    "drone": {"payoff_ratio_median": 1.3, "time_ratio_median": 1.0, "collisions": 0, "deadlocks": 0},
    "unicycle": {"payoff_ratio_median": 1.1, "time_ratio_median": 1.05, "collisions": 0, "deadlocks": 0},
    "note": "drone >= 1.3x on the procedural family (beside walls), nearer 1.2x on the donut; the unicycle below "
            "its 1.15x target (its camera is its motion); no deadlock with the stall release",
}
# the second full run (payoff ahead, the workspace pad, the rejoin rule, the unicycle's weight from TUNE_SEEDS),
# written before it: the procedural family saturates (the off rows' forward views resolve >= 94% of the decisive
# uncertainty before the robot gets there on most seeds), so the drone's pooled median stays near 1.1
PREDICTIONS_RUN2 = {
    "drone": {"procedural_median": 1.0, "donut_median": 1.7, "all_median": 1.1, "time_ratio_median": 1.0,
              "collisions": 0, "deadlocks": 0},
    "unicycle": {"procedural_median": 1.0, "donut_median": 1.1, "all_median": 1.02, "time_ratio_median": 1.0,
                 "collisions": 0, "deadlocks": 0},
}
# the unicycle's slack weight is chosen on seeds of their own (--tune-unicycle), never on SEEDS
TUNE_SEEDS: dict[str, tuple[int, ...]] = {"procedural": tuple(range(100, 108)), "donut": tuple(range(100, 108))}
TUNE_WEIGHTS = (0.1, 0.15, 0.2, 0.3, 1.0)
_LOAD0 = list(os.getloadavg())


def case_setup(family: str, seed: int, max_steps: int | None = None) -> tuple[Setup, SplatMap, float, np.ndarray]:
    c = random_case(family, seed)
    sc = make_scene("random_perception", seed) if family == "procedural" else make_scene("donut")
    maskable = np.ones(len(sc.map), dtype=bool) if sc.kinds is None else sc.kinds != KIND_GROUND
    pad = workspace_pad(sc.map.means) if family == "procedural" else None
    setup = Setup(f"{family}_{seed}", V0[family], c.start, c.goal, max_steps or MAX_STEPS[family], gap=False,
                  plan_pad=pad)
    return setup, sc.map, sc.fly_height, maskable


def _ratio(a: float | None, b: float | None) -> float | None:
    if a is None or b is None or not b > 0:
        return None
    return float(a / b)


def episode_pair(family: str, seed: int, model: str, cfg: Config, max_steps: int | None = None) -> dict:
    setup, gt, height, maskable = case_setup(family, seed, max_steps)
    dec = decisive_for(setup, gt, height)
    rows = {}
    for name in ROWS[model]:
        t0 = time.perf_counter()
        r, _ = run(setup, EXPERIMENTS[name], cfg, gt, height, maskable, decisive=dec)
        r["wall_s"] = round(time.perf_counter() - t0, 1)
        rows["off" if "off" in name else "soft"] = r
    off, soft = rows["off"], rows["soft"]
    both = off["reached"] and soft["reached"]
    return {"family": family, "model": model, "seed": seed, "kinds": list(random_case(family, seed).kinds),
            # the payoff ahead: each route point scored on the belief the robot had when it got there
            "payoff_ratio": _ratio(soft["decisive_payoff_ahead"], off["decisive_payoff_ahead"]),
            "payoff_ratio_final": _ratio(soft["decisive_payoff"], off["decisive_payoff"]),
            # each row on its own flown path's decisive set (a row that found a shorter way is not scored on
            # splats it never needed)
            "payoff_ratio_own": _ratio(soft["decisive_payoff_own"], off["decisive_payoff_own"]),
            "payoff_own_off": off["decisive_payoff_own"], "payoff_own_soft": soft["decisive_payoff_own"],
            "time_ratio": _ratio(soft["t_goal_s"], off["t_goal_s"]) if both else None,
            "collisions": soft["collisions"], "reached": soft["reached"], "deadlock": soft["deadlock"],
            "payoff_off": off["decisive_payoff_ahead"], "payoff_soft": soft["decisive_payoff_ahead"],
            "payoff_final_off": off["decisive_payoff"], "payoff_final_soft": soft["decisive_payoff"],
            "task_unc_ratio": _ratio(soft["task_unc_reduction"], off["task_unc_reduction"]),
            "collisions_off": off["collisions"], "reached_off": off["reached"], "deadlock_off": off["deadlock"],
            "n_decisive": len(dec.ids), "decisive_points": dec.n_binding_points,
            "eig_acquired_off": off["eig_acquired"], "eig_acquired_soft": soft["eig_acquired"],
            "released_s": soft["released_s"], "releases": soft["releases"],
            "min_h_s": min(off["min_h_s"], soft["min_h_s"]),
            "wall_s": round(off["wall_s"] + soft["wall_s"], 1), "episodes": [off, soft]}


def _dist(v: list[float], worst: str) -> dict:
    a = np.array([x for x in v if x is not None], dtype=np.float64)
    if not len(a):
        return {"n": 0}
    q1, med, q3 = np.percentile(a, [25, 50, 75])
    return {"n": int(len(a)), "median": float(med), "q1": float(q1), "q3": float(q3),
            "worst": float(a.min() if worst == "min" else a.max()), "missing": len(v) - int(len(a))}


def summary(rows: list[dict]) -> dict:
    out: dict = {}
    for model in ROWS:
        for fam in (*FAMILIES, "all"):
            sel = [r for r in rows if r["model"] == model and (fam == "all" or r["family"] == fam)]
            if not sel:
                continue
            out[f"{model}/{fam}"] = {
                "cases": len(sel), "payoff_ratio": _dist([r["payoff_ratio"] for r in sel], "min"),
                "payoff_ratio_final": _dist([r.get("payoff_ratio_final") for r in sel], "min"),
                "payoff_ratio_own": _dist([r.get("payoff_ratio_own") for r in sel], "min"),
                "time_ratio": _dist([r["time_ratio"] for r in sel], "max"),
                "task_unc_ratio": _dist([r["task_unc_ratio"] for r in sel], "min"),
                "collisions": int(sum(r["collisions"] for r in sel)),
                "collisions_off": int(sum(r["collisions_off"] for r in sel)),
                "deadlocks": int(sum(r["deadlock"] for r in sel)),
                "deadlocks_off": int(sum(r["deadlock_off"] for r in sel)),
                "not_reached": int(sum(not r["reached"] for r in sel)),
                "not_reached_off": int(sum(not r["reached_off"] for r in sel))}
    return out


# the rows a weight sweep compares: (the off row, the soft row whose w_pi = w_eta is swept)
TUNE_ROWS = {"unicycle": ("uni_off", "uni_soft_w0.1"), "drone": ("drone_off", "drone_soft")}
TUNE_WEIGHTS_DRONE = (3.0, 10.0, 30.0, 100.0)


def tune_unicycle(families: tuple[str, ...], weights: tuple[float, ...] = TUNE_WEIGHTS) -> dict:
    return tune_weights("unicycle", families, weights)


def tune_weights(model: str, families: tuple[str, ...], weights: tuple[float, ...]) -> dict:
    """The model's soft row at each slack weight w (w_pi = w_eta) against its off row on TUNE_SEEDS: per
    weight the median payoff-ahead and time ratios, collisions and deadlocks (the choice: the largest median
    payoff with median time ratio <= 1.1 and no collision or deadlock)."""
    off_row, soft_row = TUNE_ROWS[model]
    cfg = Config(backend="fisher", obs_every=10, dir_every=10, plots=False)
    per_w: dict[float, list[dict]] = {w: [] for w in weights}
    for fam in families:
        for seed in TUNE_SEEDS[fam]:
            setup, gt, height, maskable = case_setup(fam, seed)
            dec = decisive_for(setup, gt, height)
            off, _ = run(setup, EXPERIMENTS[off_row], cfg, gt, height, maskable, decisive=dec)
            for w in weights:
                exp = replace(EXPERIMENTS[soft_row], name=f"{soft_row}_w{w}", w_pi=w, w_eta=w)
                soft, _ = run(setup, exp, cfg, gt, height, maskable, decisive=dec)
                both = off["reached"] and soft["reached"]
                r = {"family": fam, "seed": seed, "w": w,
                     "payoff_ratio": _ratio(soft["decisive_payoff_ahead"], off["decisive_payoff_ahead"]),
                     "time_ratio": _ratio(soft["t_goal_s"], off["t_goal_s"]) if both else None,
                     "collisions": soft["collisions"], "deadlock": soft["deadlock"], "reached": soft["reached"],
                     "deadlock_off": off["deadlock"]}
                per_w[w].append(r)
                print(f"tune {fam:10s} {seed:3d} w {w:4.2f} payoff {r['payoff_ratio']} time {r['time_ratio']} "
                      f"coll {r['collisions']} deadlock {r['deadlock']}", flush=True)
    out = {"seeds": {f: list(TUNE_SEEDS[f]) for f in families}, "weights": {}}
    for w, rows in per_w.items():
        out["weights"][str(w)] = {"payoff_ratio": _dist([r["payoff_ratio"] for r in rows], "min"),
                                  "time_ratio": _dist([r["time_ratio"] for r in rows], "max"),
                                  "collisions": int(sum(r["collisions"] for r in rows)),
                                  "deadlocks": int(sum(r["deadlock"] for r in rows)),
                                  "not_reached": int(sum(not r["reached"] for r in rows)), "rows": rows}
    ok = [w for w in weights if out["weights"][str(w)]["collisions"] == 0 and out["weights"][str(w)]["deadlocks"] == 0
          and out["weights"][str(w)]["not_reached"] == 0 and out["weights"][str(w)]["time_ratio"].get("median", 9.0)
          <= 1.1]
    out["chosen"] = max(ok, key=lambda w: out["weights"][str(w)]["payoff_ratio"].get("median", 0.0)) if ok else None
    return out


def mask_cost(families: tuple[str, ...], seeds: int = 4, positions: int = 3) -> dict:
    """The EIG rate the mask costs: info_directions on the prior belief at points along the planned route,
    the default mask (beta1 0.9, beta2 0) against the paper's (1, 1), the same poses."""
    out: dict = {}
    p = Params()
    for fam in families:
        res: dict[str, list] = {"default_ms": [], "paper_ms": [], "default_n": [], "paper_n": []}
        for seed in SEEDS[fam][:seeds]:
            setup, gt, height, maskable = case_setup(fam, seed)
            belief = MapBelief(gt, setup.v0, view=VIEW)
            barrier = SafetyBarrier.from_index(SpatialIndex(belief.map), p.eps, p.beta, p.r_v, p.barrier_tol)
            start = np.array([setup.start[0], setup.start[1], height])
            goal = np.array([setup.goal[0], setup.goal[1], height])
            route, _ = route_samples(np.stack([start, goal]), None, spacing=0.5, skip=0.0)
            for j in np.linspace(0, len(route) - 1 - int(MASK_AHEAD_M / 0.5), positions).astype(int):
                wp = route[j:j + int(MASK_AHEAD_M / 0.5) + 1]
                r_min = barrier.risk_min(wp)
                yaw = float(np.arctan2(*(goal - start)[1::-1]))
                for key, (b1, b2) in (("default", (p.beta1, p.beta2)), ("paper", (1.0, 1.0))):
                    mask = risk_mask(belief.base.means, wp, r_min, b1, b2) & maskable
                    t0 = time.perf_counter()
                    info_directions(belief.fisher_prior, wp[0], yaw, mask)
                    res[f"{key}_ms"].append((time.perf_counter() - t0) * 1e3)
                    res[f"{key}_n"].append(int(mask.sum()))
        med = {k: float(np.median(v)) for k, v in res.items()}
        out[fam] = {**med, "default_hz": 1e3 / med["default_ms"], "paper_hz": 1e3 / med["paper_ms"],
                    "samples": len(res["default_ms"])}
    return out


def write(doc_rows: list[dict], stem: str, cfg_doc: dict, t_start: float, extra: dict | None = None) -> dict:
    res_dir = RESULTS / NAME
    res_dir.mkdir(parents=True, exist_ok=True)
    episodes = [e for r in doc_rows for e in r["episodes"]]
    rows = [{k: v for k, v in r.items() if k != "episodes"} for r in doc_rows]
    doc = {"machine": machine(), "commit": RUN_COMMIT, "config": cfg_doc, "seeds": {k: list(v) for k, v in
                                                                                   SEEDS.items()},
           "predictions": PREDICTIONS, "predictions_run2": PREDICTIONS_RUN2,
           "loadavg": {"start": _LOAD0, "end": list(os.getloadavg())},
           "summary": summary(rows), "rows": rows, "episodes": episodes,
           "wall_s": round(time.perf_counter() - t_start, 1), **(extra or {})}
    dest = stem_path(res_dir, NAME, stem)
    dest.parent.mkdir(parents=True, exist_ok=True)
    archive_previous(dest)
    dest.write_text(json.dumps(doc, indent=1))
    return doc


def merge(stems: list[str], out_stem: str = NAME) -> dict:
    res_dir = RESULTS / NAME
    parts = [json.loads(stem_path(res_dir, NAME, s).read_text()) for s in stems]
    rows = [r for d in parts for r in d["rows"]]
    doc = {"parts": [{k: d.get(k) for k in ("machine", "commit", "config", "loadavg", "wall_s", "mask_cost")}
                     | {"stem": s} for s, d in zip(stems, parts)],
           "seeds": parts[0]["seeds"], "predictions": parts[0]["predictions"],
           "predictions_run2": parts[0].get("predictions_run2"), "summary": summary(rows),
           "rows": rows, "episodes": [e for d in parts for e in d["episodes"]]}
    dest = stem_path(res_dir, NAME, out_stem)
    archive_previous(dest)
    dest.write_text(json.dumps(doc, indent=1))
    return doc


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="2 procedural seeds, the drone, 60 ticks (CI smoke)")
    ap.add_argument("--families", nargs="+", default=list(FAMILIES), choices=list(FAMILIES))
    ap.add_argument("--models", nargs="+", default=list(ROWS), choices=list(ROWS))
    ap.add_argument("--seeds", type=int, default=None, help="the first N of each family's fixed seeds")
    ap.add_argument("--stem", default=None)
    ap.add_argument("--merge", nargs="+", default=None, metavar="STEM")
    ap.add_argument("--mask-cost", action="store_true", help="only measure the mask's EIG rate")
    ap.add_argument("--tune-unicycle", action="store_true", help="only the unicycle's weight sweep on TUNE_SEEDS")
    ap.add_argument("--tune-drone", action="store_true", help="only the drone's weight sweep on TUNE_SEEDS")
    ap.add_argument("--tune-weights", nargs="+", type=float, default=None,
                    help=f"the weights swept (default: {list(TUNE_WEIGHTS)}; the drone's {list(TUNE_WEIGHTS_DRONE)})")
    a = ap.parse_args(argv)
    if a.merge:
        return merge(a.merge, a.stem or NAME)
    t_start = time.perf_counter()
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # a loaded 2-core machine: one thread each
    try:
        return _run(a, t_start)
    finally:
        torch.set_num_threads(threads)


def _run(a: argparse.Namespace, t_start: float) -> dict:
    if a.tune_unicycle or a.tune_drone:
        model = "unicycle" if a.tune_unicycle else "drone"
        weights = a.tune_weights or (TUNE_WEIGHTS if a.tune_unicycle else TUNE_WEIGHTS_DRONE)
        tu = tune_weights(model, tuple(a.families), tuple(weights))
        print(json.dumps({w: {k: v for k, v in d.items() if k != "rows"} for w, d in tu["weights"].items()}, indent=1))
        print("chosen", tu["chosen"])
        return write([], a.stem or f"tune_{model}", {f"tune_{model}": True}, t_start, {"tune": tu})
    if a.mask_cost:
        mc = mask_cost(tuple(a.families))
        print(json.dumps(mc, indent=1))
        return write([], a.stem or "mask_cost", {"mask_cost_only": True}, t_start, {"mask_cost": mc})
    quick = a.quick
    families = ("procedural",) if quick else tuple(a.families)
    models = ("drone",) if quick else tuple(a.models)
    n_seeds = 2 if quick else a.seeds
    max_steps = 60 if quick else None
    stem = a.stem or (f"{NAME}_quick" if quick else NAME)
    cfg = Config(backend="fisher", obs_every=10, dir_every=10, plots=False)
    cfg_doc = {"families": families, "models": models, "n_seeds": n_seeds, "quick": quick, "dt": DT,
               "rows": ROWS, "v0": V0, "max_steps": max_steps or MAX_STEPS, "backend": cfg.backend,
               "obs_every": cfg.obs_every, "dir_every": cfg.dir_every}
    out: list[dict] = []
    # seeds outermost: a run stopped early leaves the first K seeds of every family and model
    n_max = max(len(SEEDS[f]) for f in families) if n_seeds is None else n_seeds
    for i in range(n_max):
        for fam in families:
            if i >= len(SEEDS[fam]):
                continue
            seed = SEEDS[fam][i]
            for model in models:
                r = episode_pair(fam, seed, model, cfg, max_steps)
                out.append(r)
                print(f"{fam:10s} {seed:3d} {model:8s} payoff {r['payoff_off']:.3f} -> {r['payoff_soft']:.3f} "
                      f"ratio {r['payoff_ratio']} time {r['time_ratio']} coll {r['collisions']} "
                      f"reached {r['reached']}/{r['reached_off']} deadlock {r['deadlock']} ({r['wall_s']} s)",
                      flush=True)
                write(out, stem, cfg_doc, t_start)  # after every case: a stopped run keeps what it finished
    doc = write(out, stem, cfg_doc, t_start)
    print(json.dumps(doc["summary"], indent=1))
    return doc


if __name__ == "__main__":
    main()
    sys.exit(0)
