"""Perception benchmark: full direction updates (d_pi, d_eta, |grad I|) from the Fisher EIG.

A 100K-splat map (shared.maps.scenes "stonehenge" when available, else a procedural ring of
stones on a ground plane), 64x48 pixels, ground robot at a fixed height. The mask comes
from eq. 8-10 along a short straight reference path; r_min per waypoint is the distance to
the nearest splat mean minus 3 of its largest scales (a stand-in for the safety barrier's
AV@R margin). Writes docs/experiments/perception/latest.json.

    .venv/bin/python benchmarks/bench_perception.py [--threads 1] [--repeats 20] [--engine numba|torch]
        [--compare-torch]

The engine is FisherPrior's: "numba" (shared.perception.fastraster, the fused CPU kernels; default) or
"torch" (shared.perception.render.rasterize). --compare-torch also times the torch engine on the same
poses and checks the two give the same directions.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

from benchmarks.provenance import RUN_COMMIT, machine
from benchmarks.results import archive_previous, latest
from shared.maps.splatmap import SplatMap
from shared.perception.eig import (
    FisherPrior,
    ProxyEIG,
    ViewModel,
    candidate_poses,
    compare_backends,
    info_directions,
    risk_mask,
)


def procedural_stonehenge(n: int = 100_000, seed: int = 0) -> SplatMap:
    """Ring of 12 upright stones (radius 4 m) and a ground disc, surface splats."""
    rng = np.random.default_rng(seed)
    n_ground = n // 3
    n_st = n - n_ground
    # ground disc radius 6 m at z = 0, flat splats
    r = 6 * np.sqrt(rng.uniform(size=n_ground))
    a = rng.uniform(0, 2 * np.pi, n_ground)
    g_mu = np.c_[r * np.cos(a), r * np.sin(a), rng.normal(0, 0.005, n_ground)]
    g_sc = np.c_[rng.uniform(0.03, 0.06, (n_ground, 2)), np.full(n_ground, 0.005)]
    g_q = np.c_[np.ones(n_ground), np.zeros((n_ground, 3))]
    g_rgb = np.clip(np.array([0.35, 0.5, 0.25]) + rng.normal(0, 0.05, (n_ground, 3)), 0.02, 0.98)
    # stones: boxes 0.8 x 0.4 x 2.0 m, splats on their surfaces
    k = rng.integers(0, 12, n_st)
    ang = 2 * np.pi * k / 12
    size = np.array([0.4, 0.8, 2.0])
    face = rng.integers(0, 6, n_st)
    loc = rng.uniform(-0.5, 0.5, (n_st, 3)) * size
    axis, sign = face // 2, np.where(face % 2 == 0, -1.0, 1.0)
    loc[np.arange(n_st), axis] = sign * size[axis] / 2
    loc[:, 2] += size[2] / 2
    c, s = np.cos(ang), np.sin(ang)
    st_mu = np.c_[4 * c + c * loc[:, 0] - s * loc[:, 1], 4 * s + s * loc[:, 0] + c * loc[:, 1], loc[:, 2]]
    st_sc = rng.uniform(0.02, 0.05, (n_st, 3))
    st_sc[np.arange(n_st), axis] = 0.004  # flat along the face normal (face-local axes ~ stone axes)
    half = ang / 2
    st_q = np.c_[np.cos(half), np.zeros(n_st), np.zeros(n_st), np.sin(half)]
    st_rgb = np.clip(0.55 + rng.normal(0, 0.06, (n_st, 1)) + np.zeros((n_st, 3)), 0.02, 0.98)
    means = np.vstack([g_mu, st_mu])
    quats = np.vstack([g_q, st_q])
    scales = np.vstack([g_sc, st_sc])
    opac = np.r_[rng.uniform(0.6, 0.99, n_ground), rng.uniform(0.5, 0.99, n_st)]
    rgb = np.vstack([g_rgb, st_rgb])
    pos_var = rng.uniform(1e-4, 4e-2, n).astype(np.float32)
    return SplatMap.from_activated(means, quats, scales, opac, rgb, pos_var=pos_var)


def load_map(n: int) -> tuple[SplatMap, str]:
    try:
        from shared.maps.scenes import make_scene  # being written concurrently; optional

        sc = make_scene("stonehenge")
        return sc.map, "scenes.stonehenge"
    except Exception:  # noqa: BLE001 - fall back to the procedural map
        return procedural_stonehenge(n), "procedural_stonehenge"


def _time_directions(field, p0, yaw, mask, repeats):
    info_directions(field, p0, yaw, mask)  # warm-up (numba cache load / torch.func tracing)
    times, tms, cpu = [], [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.thread_time()
        dirs = info_directions(field, p0, yaw, mask)
        times.append(time.perf_counter() - t)
        cpu.append(time.thread_time() - c)
        tms.append(dirs.timings)
    split = {k: float(np.median([tm.get(k, 0.0) for tm in tms])) * 1e3 for k in
             ("culling", "pairs", "compositing", "fisher", "differences")}
    split["cpu_ms_median"] = float(np.median(cpu)) * 1e3  # this thread's CPU time per update
    return dirs, times, split


def _in_loop(m: SplatMap, view: ViewModel, means: np.ndarray, tree: cKDTree, p0: np.ndarray, goal: np.ndarray,
             beta1: float, beta2: float, engine: str, n_updates: int = 40, step_m: float = 0.05,
             turn_rad: float = 0.1) -> dict:
    """What the eig service does per update (services/eig/service.py: the risk mask along the path
    ahead, the current view added to the prior after moving prior_move_m or turning prior_turn_rad,
    the directions), for a robot moving step_m and turning turn_rad per update (0.5 m/s at 10 Hz,
    a camera that sweeps): the in-loop rate, prior views included."""
    from services.eig.service import EigConfig

    cfg = EigConfig()
    field = FisherPrior(m, view=view, dtype=torch.float32, engine=engine)
    d = (goal - p0) / np.linalg.norm(goal - p0)
    last: tuple[np.ndarray, float] | None = None
    times, cpu, adds = [], [], 0
    for k in range(n_updates):
        p = p0 + d * step_m * (k % 20)
        yaw = 0.6 * math.sin(turn_rad * k / 0.6)
        t, c = time.perf_counter(), time.thread_time()
        wps = np.linspace(p, p + d * cfg.horizon_m, cfg.n_waypoints)
        dd, j = tree.query(wps)
        mask = risk_mask(means, wps, dd - 3 * m.scales[j].max(1), beta1, beta2, tree=tree)
        if last is None or (np.linalg.norm(p - last[0]) > cfg.prior_move_m
                            or abs(math.remainder(yaw - last[1], 2 * math.pi)) > cfg.prior_turn_rad):
            field.add_view(view.camera(p, yaw))
            last, adds = (p.copy(), yaw), adds + 1
        info_directions(field, p, yaw, mask)
        times.append(time.perf_counter() - t)
        cpu.append(time.thread_time() - c)
    med = float(np.median(times[1:]))
    # cpu_*: this thread's CPU time per update (time.thread_time): on a shared machine the wall time is
    # a share of a core, the CPU time what an update costs (the rate one free core would give)
    return {"hz_mean": float(len(times[1:]) / np.sum(times[1:])), "ms_median": med * 1e3,
            "ms_p90": float(np.percentile(times[1:], 90)) * 1e3,
            "cpu_ms_mean": float(np.mean(cpu[1:])) * 1e3, "cpu_ms_median": float(np.median(cpu[1:])) * 1e3,
            "cpu_hz_mean": float(len(cpu[1:]) / np.sum(cpu[1:])), "updates": n_updates, "prior_views_added": adds,
            "step_m": step_m, "turn_rad_per_update": turn_rad, "prior_move_m": cfg.prior_move_m,
            "prior_turn_rad": cfg.prior_turn_rad, "far": view.far}


def main(threads: int = 1, repeats: int = 20, n: int = 100_000, width: int = 64, height: int = 48,
         out: str = str(latest("perception")), engine: str = "numba", compare_torch: bool = False) -> dict:
    torch.set_num_threads(threads)
    load_before = os.getloadavg()[0]  # other jobs on this 2-core machine distort every timing
    m, source = load_map(n)
    means = m.means.astype(np.float64)
    # robot inside the ring, heading towards a stone; reference path of 10 waypoints
    p0 = np.array([1.5, -0.4, 0.5])
    yaw = 0.0
    goal = np.array([3.2, 0.0, 0.5])
    wps = np.linspace(p0, goal, 10)
    tree = cKDTree(means)
    d, j = tree.query(wps)
    r_min = d - 3 * m.scales[j].max(1)
    beta1, beta2 = 1.0, 1.0
    t = time.perf_counter()
    mask = risk_mask(means, wps, r_min, beta1, beta2, tree=tree)
    t_mask = time.perf_counter() - t
    view = ViewModel(width=width, height=height, fov_x_deg=60.0, far=8.0)
    field = FisherPrior(m, view=view, dtype=torch.float32, engine=engine)
    field.add_view(view.camera(p0, yaw + math.pi / 2), mask)  # one earlier view: a non-trivial prior
    t = time.perf_counter()
    field.add_view(view.camera(p0 - [0.3, 0, 0], yaw + math.pi / 2))  # what the service does per pose taken
    t_add_view = time.perf_counter() - t
    field.H[:] = 0
    field.add_view(view.camera(p0, yaw + math.pi / 2), mask)
    dirs, times, split = _time_directions(field, p0, yaw, mask, repeats)
    med = float(np.median(times))
    cmp = {}
    if compare_torch and engine != "torch":
        ft = FisherPrior(m, view=view, dtype=torch.float32, engine="torch")
        ft.add_view(view.camera(p0, yaw + math.pi / 2), mask)
        dt, tt, st = _time_directions(ft, p0, yaw, mask, max(3, repeats // 5))
        cmp = {"torch_direction_ms_median": float(np.median(tt)) * 1e3, "torch_split_ms": st,
               "torch_eig_rel_diff": abs(dt.eig - dirs.eig) / abs(dt.eig),
               "torch_d_pi_max_diff": float(np.abs(dt.d_pi - dirs.d_pi).max()),
               "torch_d_eta_equal": bool(np.array_equal(dt.d_eta, dirs.d_eta))}
    loop = _in_loop(m, view, means, tree, p0, goal, beta1, beta2, engine)
    proxy = ProxyEIG.from_map(m)
    t = time.perf_counter()
    dp = info_directions(proxy, p0, yaw, mask, step_pos=0.05, step_yaw=0.01)
    t_proxy = time.perf_counter() - t
    P, Y = candidate_poses(p0, yaw, radius=0.8, n_positions=6, n_headings=8)
    rho, pval, _, _ = compare_backends(field, proxy, P, Y, mask)
    res = {
        "direction_hz": 1.0 / med, "direction_ms_median": med * 1e3,
        "direction_ms_p90": float(np.percentile(times, 90)) * 1e3,
        "width": width, "height": height, "n_splats": len(m), "n_masked": int(mask.sum()),
        "views_per_update": 1 + 4 + 2 + 6, "backend": "fisher", "device": "cpu", "dtype": "float32",
        "compute_dtype": "float64" if engine == "numba" else "float32 projection, float64 compositing",
        "engine": engine, "threads": threads, "split_ms": split, "add_view_all_splats_ms": t_add_view * 1e3,
        "mask_ms": t_mask * 1e3, "map": source,
        "eig": dirs.eig, "grad_norm": dirs.grad_norm, "d_pi": dirs.d_pi.tolist(), "d_eta": dirs.d_eta.tolist(),
        "proxy_direction_ms": t_proxy * 1e3, "proxy_d_pi": dp.d_pi.tolist(),
        "spearman_fisher_vs_proxy": rho, "spearman_pvalue": pval, "n_candidates": len(P),
        "machine": machine(), "commit": RUN_COMMIT, "cpu_count": os.cpu_count(),
        "load_avg_1m_before": load_before, "load_avg_1m_after": os.getloadavg()[0], "in_loop": loop, **cmp,
    }
    os.makedirs(os.path.dirname(out), exist_ok=True)
    archive_previous(Path(out))
    with open(out, "w") as f:
        json.dump(res, f, indent=2)
    return res


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=1, help="torch threads (numba runs on one)")
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--engine", default="numba", choices=["numba", "torch"])
    ap.add_argument("--compare-torch", action="store_true")
    ap.add_argument("--out", default=str(latest("perception")))
    a = ap.parse_args()
    print(json.dumps(main(threads=a.threads, repeats=a.repeats, n=a.n, engine=a.engine,
                          compare_torch=a.compare_torch, out=a.out), indent=2))
