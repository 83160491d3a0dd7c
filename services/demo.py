"""The main job: start the whole graph, send a goal over HTTP, watch it, record it.

Starts `deploy/graph.toml` through the supervisor on free loopback ports, waits for
every service's liveliness, POSTs a goal to the gateway, shows progress from the Zenoh
telemetry until the goal is reached or aborted (or a deadline passes), stops the graph
with SIGINT and writes `summary.json`. The graph's recorder service (services.recorder)
writes the rerun recording `logs/run.rrd` (splats, trajectory, goal, barrier values over
time; open it with `rerun logs/run.rrd`); the demo prints its path.
"""

from __future__ import annotations

import json
import os
import re
import secrets
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def parse_xyz(text: str | None, what: str = "--translate") -> tuple[float, float, float] | None:
    """"X,Y,Z" -> three finite floats (None for None or ""); ValueError naming `what` otherwise."""
    if text is None or not text.strip():
        return None
    try:
        v = tuple(float(t) for t in text.replace(" ", "").split(","))
    except ValueError:
        v = ()
    if len(v) != 3 or not all(np.isfinite(v)):
        raise ValueError(f"{what}: expected X,Y,Z (three finite numbers), got {text!r}")
    return (v[0], v[1], v[2])


def _fmt(v: float | None, nd: int) -> str:
    return "-" if v is None else f"{v:.{nd}f}"


def load_scene(scene: str | None, ply: str | None = None, scale: float = 1.0,
               translate: tuple[float, float, float] | None = None, seed: int = 0):  # -> shared.maps.scenes.Scene
    """The built-in scene, or a PLY moved by scale and translation (x_world = scale * x_file + t) wrapped
    as a Scene (shared.maps.scenes.scene_from_map), as the graph's map store loads it."""
    from shared.maps.scenes import make_scene, scene_from_map

    if ply is None:
        return make_scene(scene or "stonehenge", seed=seed)
    from shared.maps.ply import read_ply

    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"--scale: expected a positive number, got {scale}")
    m = read_ply(ply, scale=scale, translation=None if translate is None else np.asarray(translate))
    return scene_from_map(Path(ply).stem, m)


def start_goal(sc, seed: int = 0) -> tuple[list[float], list[float]]:
    """A start and a goal derived from the scene: the ends of a diameter of its start circle, at its
    fly height, clear of every splat (shared.maps.scenes.antipodal_pairs)."""
    from shared.maps.scenes import antipodal_pairs

    starts, goals = antipodal_pairs(sc, 1, seed=seed)
    return [round(float(v), 3) for v in starts[0]], [round(float(v), 3) for v in goals[0]]


def map_sets(ply: str | None, scale: float = 1.0, translate: tuple[float, float, float] | None = None) -> list[str]:
    """The graph vars (--set KEY=VALUE) that make map store and simulator load `ply` (deploy/graph.toml)."""
    if ply is None:
        return []
    t = "" if translate is None else ",".join(f"{v:g}" for v in translate)
    return ["scene=", f"ply={Path(ply).resolve()}", f"ply_scale={scale:g}", f"ply_translation={t}"]


def free_port() -> int:
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _http(method: str, url: str, token: str, body: dict | None = None, timeout: float = 5.0) -> dict:
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url, data=data, method=method,
                                 headers={"Authorization": f"Bearer {token}", "Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=timeout) as r:
        return json.loads(r.read())


def run_demo(scene: str, out_dir: Path, seed: int = 0, timeout_s: float = 120.0, ply: str | None = None,
             scale: float = 1.0, translate: tuple[float, float, float] | None = None) -> int:
    from shared.wire.config import zenoh_config
    from shared.wire.keys import Keys
    from shared.wire.node import ServiceNode

    sc = load_scene(scene, ply, scale, translate, seed)
    start, goal = start_goal(sc, seed)
    demo_start = ",".join(f"{v:g}" for v in start)
    out_dir = out_dir.resolve()
    log_dir = out_dir / "logs"
    log_dir.mkdir(parents=True, exist_ok=True)
    token = secrets.token_urlsafe(16)
    port = free_port()
    env = dict(os.environ, SPLATPILOT_TOKEN=token)
    cmd = [sys.executable, "-m", "deploy.supervisor", str(ROOT / "deploy" / "graph.toml"), "--log-dir", str(log_dir),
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
            gid = _http("POST", f"http://127.0.0.1:{port}/goals", token,
                        {"position": goal, "tolerance": 0.3},
                        timeout=35.0)["id"]  # the gateway answers once the planner has a route (<= 30 s)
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
    from services.operator import headless_hint, recording_files, recording_out

    recording = recording_out(ROOT / "deploy" / "graph.toml", log_dir)  # the graph's recorder --out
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
