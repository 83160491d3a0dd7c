"""`splatpilot demo`, the main job, in its two modes.

Through the services (run_demo): starts `deploy/graph.toml` through the supervisor on free
loopback ports, waits for every service's liveliness, POSTs a goal to the gateway, shows
progress from the Zenoh telemetry until the goal is reached or aborted (or a deadline passes),
stops the graph with SIGINT and writes `summary.json`. The graph's recorder service
(services.recorder) writes the rerun recording `logs/run.rrd` (splats, trajectory, goal,
barrier values over time; open it with `rerun logs/run.rrd`); the demo prints its path.

In-process (demo_in_process, `--in-process`): the library loop alone, no services.
"""

from __future__ import annotations

import json
import math
import os
import re
import secrets
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np

from services.cli.floater_warn import warn_floaters
from services.cli.paths import DEFAULT_GRAPH, ROOT
from services.cli.recording import headless_hint, recording_files, recording_out
from services.cli.scene_args import load_scene, map_sets, start_goal
from shared.osutil import free_port


def _fmt(v: float | None, nd: int) -> str:
    return "-" if v is None else f"{v:.{nd}f}"


def _http(method: str, url: str, token: str, body: dict | None = None, timeout: float = 5.0) -> dict:
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url, data=data, method=method,
                                 headers={"Authorization": f"Bearer {token}", "Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=timeout) as r:
        return json.loads(r.read())


GOAL_RETRY_S = 30.0  # [s] how long the demo retries a goal the gateway answers 503 for


def post_goal(url: str, token: str, body: dict, retry_s: float = GOAL_RETRY_S) -> dict:
    """POST the goal; a 503 (no controller or map store answered the gateway: the graph has only just come
    up, or a service is being restarted) is retried after its Retry-After, for up to retry_s. The gateway
    has dropped a goal it answered 503 for, so the retry is a new goal, not a second one. Any other error,
    or a 503 after retry_s, is raised."""
    deadline = time.monotonic() + retry_s
    while True:
        try:
            return _http("POST", url, token, body, timeout=35.0)  # answered once the planner has a route (<= 30 s)
        except urllib.error.HTTPError as e:
            if e.code != 503 or time.monotonic() >= deadline:
                raise
            try:
                wait = min(max(float(e.headers.get("Retry-After", "1")), 0.1), 5.0)
            except ValueError:
                wait = 1.0
            try:
                detail = json.loads(e.read() or b"{}").get("detail", e.reason)
            except (ValueError, AttributeError):
                detail = e.reason
            print(f"demo: the gateway answered 503 ({detail}); trying the goal again in {wait:g} s",
                  file=sys.stderr, flush=True)
            time.sleep(wait)


def run_demo(scene: str, out_dir: Path, seed: int = 0, timeout_s: float = 120.0, ply: str | None = None,
             scale: float = 1.0, translate: tuple[float, float, float] | None = None) -> int:
    from shared.wire.config import zenoh_config
    from shared.wire.keys import Keys
    from shared.wire.node import ServiceNode

    sc = load_scene(scene, ply, scale, translate, seed)
    start, goal = start_goal(sc, seed)
    if ply is not None:  # your own map: say when the start or goal is inside floaters
        warn_floaters(sc.map, {"start": np.asarray(start), "goal": np.asarray(goal)})
    demo_start = ",".join(f"{v:g}" for v in start)
    out_dir = out_dir.resolve()
    log_dir = out_dir / "logs"
    log_dir.mkdir(parents=True, exist_ok=True)
    token = secrets.token_urlsafe(16)
    port = free_port()
    env = dict(os.environ, SPLATPILOT_TOKEN=token)
    cmd = [sys.executable, "-m", "deploy.supervisor", str(DEFAULT_GRAPH), "--log-dir", str(log_dir),
           "--set", f"gateway_port={port}", *(["--set", f"scene={scene}"] if ply is None else []),
           "--set", f"start={demo_start}",
           "--set", "model=drone"]
    for kv in map_sets(ply, scale, translate):
        cmd += ["--set", kv]
    print(f"demo: {sc.description if ply else 'scene ' + scene}, {len(sc.map)} splats; from {start} to {goal} "
          f"at the scene's fly height")
    print(f"demo: starting the graph (logs in {log_dir})", flush=True)
    sup = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    telemetry: list[dict] = []
    summary: dict = {"mode": "services", "scene": scene if ply is None else None, "ply": ply, "start": start,
                     "goal": goal}
    try:
        deadline = time.monotonic() + 120
        router = None
        seen: list[str] = []
        for line in sup.stdout:
            seen.append(line)
            if "configuration error" in line or line.startswith("  | "):
                sys.stderr.write(line)  # the cause as the supervisor found it: the service's last log lines
            found = re.search(r"router (tcp/[0-9.]+:[0-9]+)", line)
            if found and router is None:
                router = found.group(1)
            if "all" in line and "services alive" in line:
                break
            if time.monotonic() > deadline:
                raise RuntimeError("the graph did not come up in 120 s")
        if router is None or sup.poll() is not None:
            sup.wait(30)
            if not any("configuration error" in line for line in seen):
                sys.stderr.write("".join(seen[-15:]))
            print(f"demo: the graph did not come up (supervisor rc={sup.returncode}); see {log_dir}/supervisor.log",
                  file=sys.stderr)
            return sup.returncode or 1
        print(f"demo: graph alive (router {router}, gateway http://127.0.0.1:{port}); watch it live on the "
              f"dashboard http://127.0.0.1:{port}/ (token {token})", flush=True)
        # the bus is authenticated: watch as the run's read-only operator identity
        os.environ.setdefault("SPLATPILOT_ZENOH_CREDENTIALS", str(log_dir / "zenoh-auth" / "operator.json"))
        with ServiceNode("demo", Keys("r0"), zenoh_config(connect=[router])) as node:
            node.subscribe(node.keys.ctrl_telemetry, "ctrl.telemetry", telemetry.append)
            t0 = time.monotonic()
            gid = post_goal(f"http://127.0.0.1:{port}/goals", token, {"position": goal, "tolerance": 0.3})["id"]
            status = "active"
            d0 = None
            while time.monotonic() - t0 < timeout_s:
                time.sleep(0.25)
                status = _http("GET", f"http://127.0.0.1:{port}/goals/{gid}", token)["status"]
                if telemetry:
                    p = np.asarray(telemetry[-1]["x"])[:3]
                    d = float(np.linalg.norm(p - np.asarray(goal)))
                    d0 = d0 or d
                    h = telemetry[-1].get("h_s")
                    frac = max(0.0, 1 - d / d0)
                    sys.stderr.write(f"\rdemo [{'#' * int(30 * frac)}{'.' * (30 - int(30 * frac))}] "
                                     f"{d:5.2f} m to go  h_s={h if h is None else round(h, 3)}  {status}   ")
                if status != "active":
                    break
            sys.stderr.write("\n")
            elapsed = time.monotonic() - t0
        hs = [t["h_s"] for t in telemetry if t.get("h_s") is not None]
        statuses: dict[str, int] = {}
        for t in telemetry:
            statuses[t["status"]] = statuses.get(t["status"], 0) + 1
        lat = [t["latency_ms"] for t in telemetry if t.get("latency_ms") is not None]
        summary.update(goal_status=status, time_to_goal_s=elapsed if status == "reached" else None,
                       ticks=len(telemetry), min_h_s=min(hs) if hs else None, qp_status=statuses,
                       latency_ms_p50=float(np.percentile(lat, 50)) if lat else None,
                       latency_ms_p99=float(np.percentile(lat, 99)) if lat else None,
                       model=telemetry[-1].get("model") if telemetry else None,
                       perception_ticks=sum(1 for t in telemetry if t.get("perception")),
                       slack_active_ticks=sum(1 for t in telemetry if (t.get("delta_pi") or 0.0) > 1e-6
                                              or (t.get("delta_eta") or 0.0) > 1e-6))
    finally:
        sup.send_signal(signal.SIGINT)
        try:
            sup.wait(timeout=20)
        except subprocess.TimeoutExpired:
            sup.kill()
    collisions = sum(1 for _ in open(log_dir / "simulator.log") if "collision" in _.lower() and "contact" in _.lower())
    summary["collision_log_lines"] = collisions
    recording = recording_out(DEFAULT_GRAPH, log_dir)  # the graph's recorder --out
    summary["recording"] = str(recording) if recording.exists() else None
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    print(f"demo: goal {summary.get('goal_status')}"
          + (f" in {summary['time_to_goal_s']:.1f} s" if summary.get("time_to_goal_s") else "")
          + f"; min h_s {_fmt(summary.get('min_h_s'), 3)} m, control latency p50 "
          f"{_fmt(summary.get('latency_ms_p50'), 1)} ms"
          + f"; model {summary.get('model')}, perception rows on {summary.get('perception_ticks')} of "
          f"{summary.get('ticks')} ticks")
    if summary["recording"]:
        files = recording_files(recording)  # closed segments run.part<k>.rrd, then run.rrd (one recording)
        to_open = " ".join([str(f) for f in files if ".part" in f.name] + [str(recording)])
        print(f"demo: summary {out_dir / 'summary.json'}, recording {recording}; open it with: rerun {to_open}")
        if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            print(f"demo: {headless_hint(to_open)}")
    else:
        print(f"demo: summary {out_dir / 'summary.json'}; no recording at {recording} (see {log_dir}/recorder.log)")
    return 0 if summary.get("goal_status") == "reached" else 1


def _git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=ROOT, timeout=5).stdout.strip() or "unknown"
    except Exception:
        return "unknown"


def demo_in_process(scene_name: str, out_dir: Path, seed: int = 0, duration_s: float = 60.0, ply: str | None = None,
                    scale: float = 1.0, translate: tuple[float, float, float] | None = None) -> int:
    """Closed loop of the library alone: the planner's route, the path tracker and the AV@R
    filter fly the double integrator across the scene (shared.planning.navigate);
    ground-truth contact checked at every step."""
    from shared.params import Params
    from shared.planning.navigate import navigate
    from shared.safety.contact import GroundTruthContact
    from shared.safety.dynamics import make_model

    t0 = time.perf_counter()
    scene = load_scene(scene_name, ply, scale, translate, seed)
    prm = Params()
    print(f"demo: scene {scene.name}: {len(scene.map)} splats, built in {time.perf_counter() - t0:.1f} s")
    start, goal = start_goal(scene, seed)
    if ply is not None:  # your own map: say when the start or goal is inside floaters
        warn_floaters(scene.map, {"start": np.asarray(start), "goal": np.asarray(goal)}, prm)
    starts, goals = np.array([start]), np.array([goal])
    res = navigate(scene.map, starts[0], goals[0], make_model("drone"), prm, duration_s=duration_s)
    contact = GroundTruthContact(scene.map, prm.r_v)
    clear = np.array([contact.clearance(p)[0] for p in res.positions])
    min_clear = float(clear.min())
    out_dir.mkdir(parents=True, exist_ok=True)
    summary = {
        "mode": "in-process", "scene": scene.name, "ply": ply, "n_splats": len(scene.map), "start": starts[0].tolist(),
        "goal": goals[0].tolist(), "reached": res.reached, "reason": res.reason,
        "time_to_goal_s": None if math.isnan(res.t_goal_s) else res.t_goal_s,
        "collisions": int((clear < 0).sum()), "min_clearance_m": min_clear, "min_h_s": float(res.h_s.min()),
        "step_ms_median": float(np.median(res.step_ms)) if len(res.step_ms) else None,
        "step_ms_p90": float(np.percentile(res.step_ms, 90)) if len(res.step_ms) else None,
        "plan_ms": res.plan_ms, "grid_ms": res.grid_ms, "replans": res.replans,
        "qp_status": res.status_counts, "safety_modes": res.mode_counts, "params": prm.as_dict(),
        "commit": _git_commit(),
    }
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    rows = [{"t": k * res.dt, "p": p.tolist(), "v": v.tolist(), "clearance": float(c)}
            for k, (p, v, c) in enumerate(zip(res.positions, res.velocities, clear))]
    (out_dir / "trajectory.json").write_text(json.dumps(rows))
    verdict = f"reached the goal in {res.t_goal_s:.1f} s" if res.reached else f"did NOT reach the goal ({res.reason})"
    plans = ", ".join(f"{t:.0f}" for t in res.plan_ms)
    print(f"demo: {verdict}; min clearance {min_clear:.3f} m, min h_s {res.h_s.min():.3f} m, "
          f"filter step median {summary['step_ms_median']:.3f} ms, plan {plans} ms")
    print(f"demo: summary {out_dir / 'summary.json'}, trajectory {out_dir / 'trajectory.json'}")
    return 0 if res.reached and min_clear >= 0 else 1
