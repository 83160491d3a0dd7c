"""Look-then-pass through the services (issue 32 items 3 and 4): a real router, map store, safety
service, simulator, controller, the eig service (python -m services.eig --predict: the Fisher of
the planner's candidate views, eig/predict) and the looking planner (python -m
services.planner.looking) in subprocesses, on the side_gap wall (tests/services/test_lookpass_services*.py).

The belief: the scene's means with the wall near the gap uncertain (sigma SIGMA, written into the
store's PLY as its pos_var column: closed on the belief, open on the means; the simulator flies the
means). The camera looks back (heading pi: the double integrator has no heading of its own), so
the views on the way see nothing of the wall: only the look, the camera aimed at the passage by
the controller's hold, can open it. This process is the operator: it sets the goal (ctrl.goal)
and records plan.path, ctrl.telemetry (every tick), the slow state, the observations and the
collisions."""

from __future__ import annotations

import contextlib
import math
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.look_then_pass import SIDE_GAP, prior
from shared.maps.ply import write_ply
from shared.maps.scenes import make_scene
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode
from tests.helpers_proc import child_env, python_module, router, start_process, wait_until

KEYS = Keys("r0")
SIGMA = 0.11  # the prior std-dev near the gap [m]: the decision counts on a few views (3 in process)
START, GOAL = (-2.0, 0.0), (2.0, 0.0)
GAP_Y = 1.6  # side_gap: the gap's centre (x = 0)
OBS_HZ = 2.0  # the simulator's views [Hz]; the looking planner counts one view every 1 / OBS_HZ s (--look-view-period)
SCENE_DENSITY = 120.0  # splats per m^2 (the benchmark's 300 makes 23K; 7K here: the decision's renders are short)


def in_gap(p: np.ndarray) -> bool:
    """Within the wall's thickness and the gap's width (x = 0, y = GAP_Y -+ 0.4)."""
    return abs(float(p[0])) < 0.3 and abs(float(p[1]) - GAP_Y) < 0.6


def run_look(tmp_path: Path, *, fuse: bool, hold_s: float = 6.0, reach_s: float = 90.0,
             looking: bool = True) -> dict[str, Any]:
    """Start the stack, set the goal, wait for its end; what was seen (module docstring). fuse
    False: the store does not fuse the observations, so looking changes nothing; looking False:
    the plain planner (perception off: the belief route). t_goal_s: from the first route's arrival
    to the goal's end (the simulator runs in real time), so the decision's own time is apart
    (decided_s: the goal query's answer, cold numba caches included)."""
    scene = make_scene("side_gap", density=SCENE_DENSITY, y_high=3.2)
    h = scene.fly_height
    belief = scene.map.with_pos_var(prior(scene.map, SIGMA, SIDE_GAP).astype(np.float32))
    ply, truth = tmp_path / "side_gap_prior.ply", tmp_path / "side_gap.ply"
    write_ply(ply, belief)
    write_ply(truth, scene.map.with_pos_var(None))
    seen: dict[str, list] = {"plans": [], "telemetry": [], "states": [], "obs": [], "collisions": [], "status": []}
    lock = threading.Lock()

    def keep(name: str):
        def cb(body: dict) -> None:
            with lock:
                seen[name].append({**body, "_t": time.monotonic()})
        return cb

    with contextlib.ExitStack() as st:
        ep = st.enter_context(router(tmp_path))

        def start(name: str, module: str, *args: str):
            return st.enter_context(start_process(python_module(module, "--connect", ep, *args),
                                                  tmp_path / f"{name}.log", env=child_env(OMP_NUM_THREADS="1")))

        store = start("map_store", "services.map_store", "--ply", str(ply), "--version-hz", "5",
                      *(("--fuse-observations",) if fuse else ()))
        safety = start("safety", "services.safety", "--model", "double_integrator")
        sim = start("simulator", "services.simulator", "--model", "double_integrator", "--ply", str(truth),
                    f"--position={START[0]},{START[1]},{h}", f"--heading={math.pi}", "--rate-hz", "20",
                    "--obs-hz", str(OBS_HZ))
        # (the first decision compiles numba kernels where their caches are cold: a minute under load)
        ctrl = start("controller", "services.controller", "--model", "double_integrator", "--planner", "required",
                     "--plan-timeout", "150")
        eig = start("eig", "services.eig", "--model", "double_integrator", "--predict") if looking else None
        planner = start("planner", "services.planner.looking" if looking else "services.planner", "--model",
                        "double_integrator", "--lazy-grid", "--look-hold", str(hold_s),
                        "--look-view-period", str(1.0 / OBS_HZ))
        node = st.enter_context(ServiceNode("tester", KEYS, zenoh_config(connect=[ep])))
        node.subscribe(KEYS.plan_path, "plan.path", keep("plans"))
        node.subscribe(KEYS.ctrl_telemetry, "ctrl.telemetry", keep("telemetry"))
        node.subscribe(KEYS.sim_state_slow, "sim.state", keep("states"))
        node.subscribe(KEYS.sim_observation, "sim.observation", keep("obs"))
        node.subscribe(KEYS.sim_collision, "sim.collision", keep("collisions"))
        node.subscribe(KEYS.ctrl_goal_status, "ctrl.goal_status", keep("status"))
        for name, p in (("map_store", store), ("safety", safety), ("simulator", sim), ("controller", ctrl),
                        ("planner", planner), ("eig", eig)):
            if p is not None:
                p.wait_for_log(f"{name}: ready", timeout=90)
        t0 = time.monotonic()
        (reply,) = node.get(KEYS.ctrl_goal, "ctrl.goal", {"op": "set", "id": "g1", "position": [*GOAL, h],
                                                         "tolerance": 0.3}, timeout=160)
        decided_s = time.monotonic() - t0

        def over() -> dict | None:
            with lock:
                done = [s for s in seen["status"] if s.get("id") == "g1"
                        and s["status"] in ("reached", "aborted", "unreachable", "canceled")]
            return done[0] if done else None

        end = wait_until(over, reach_s, "the goal's end", interval=0.2)
        final = end["status"]
        with lock:
            first_route = min((p["_t"] for p in seen["plans"] if p.get("goal_id") == "g1"), default=end["_t"])
        t_goal_s = end["_t"] - first_route
        (status,) = node.get(KEYS.sim_status, "sim.status", {"op": "status"}, timeout=10)
        took_s = time.monotonic() - t0
        logs = {name: p.log() for name, p in (("planner", planner), ("controller", ctrl), ("map_store", store),
                                               ("eig", eig)) if p is not None}
    with lock:
        return {**{k: list(v) for k, v in seen.items()}, "reply": reply, "final": final, "sim_status": status,
                "decided_s": decided_s, "took_s": took_s, "t_goal_s": t_goal_s, "logs": logs, "fly_height": h}


def check_safe(run: dict[str, Any]) -> None:
    """h_s >= 0 at every tick (the controller's telemetry: the belief barrier at each state), no
    contact with the ground truth (the simulator's exact checks)."""
    hs = [t["h_s"] for t in run["telemetry"] if t.get("h_s") is not None]
    assert len(hs) > 100, len(hs)
    assert min(hs) >= 0.0, min(hs)
    assert not run["collisions"] and run["sim_status"]["collisions"] == 0, (run["collisions"], run["sim_status"])


def held_at(run: dict[str, Any], look: dict[str, Any]) -> list[dict]:
    """The ticks the controller held the robot, checked to be at the viewpoint."""
    held = [t for t in run["telemetry"] if t.get("look_hold")]
    vp = np.asarray(look["viewpoint"])
    for t in held:
        assert np.linalg.norm(np.asarray(t["x"])[:3] - vp) < 0.3, (t["x"], vp)
    return held
