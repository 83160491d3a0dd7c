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
DEMO_START = "-5.0,0.0,1.0"
DEMO_GOAL = [0.0, 5.0, 1.0]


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


def run_demo(scene: str, out_dir: Path, seed: int = 0, timeout_s: float = 120.0) -> int:
    from shared.wire.config import zenoh_config
    from shared.wire.keys import Keys
    from shared.wire.node import ServiceNode

    out_dir = out_dir.resolve()
    log_dir = out_dir / "logs"
    log_dir.mkdir(parents=True, exist_ok=True)
    token = secrets.token_urlsafe(16)
    port = free_port()
    env = dict(os.environ, SPLATPILOT_TOKEN=token)
    cmd = [sys.executable, "-m", "deploy.supervisor", str(ROOT / "deploy" / "graph.toml"), "--log-dir", str(log_dir),
           "--set", f"gateway_port={port}", "--set", f"scene={scene}", "--set", f"start={DEMO_START}",
           "--set", "model=drone"]
    print(f"demo: starting the graph (logs in {log_dir})", flush=True)
    sup = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    telemetry: list[dict] = []
    summary: dict = {"mode": "services", "scene": scene, "start": [float(v) for v in DEMO_START.split(",")],
                     "goal": DEMO_GOAL}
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
        print(f"demo: graph alive (router {router}, gateway http://127.0.0.1:{port})", flush=True)
        # the bus is authenticated: watch as the run's read-only operator identity
        os.environ.setdefault("SPLATPILOT_ZENOH_CREDENTIALS", str(log_dir / "zenoh-auth" / "operator.json"))
        with ServiceNode("demo", Keys("r0"), zenoh_config(connect=[router])) as node:
            node.subscribe(node.keys.ctrl_telemetry, "ctrl.telemetry", telemetry.append)
            t0 = time.monotonic()
            gid = _http("POST", f"http://127.0.0.1:{port}/goals", token,
                        {"position": DEMO_GOAL, "tolerance": 0.3},
                        timeout=30.0)["id"]  # the gateway answers once the planner has a route (<= 20 s)
            status = "active"
            d0 = None
            while time.monotonic() - t0 < timeout_s:
                time.sleep(0.25)
                status = _http("GET", f"http://127.0.0.1:{port}/goals/{gid}", token)["status"]
                if telemetry:
                    p = np.asarray(telemetry[-1]["x"])[:3]
                    d = float(np.linalg.norm(p - DEMO_GOAL))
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
        lat = [t["latency_ms"] for t in telemetry]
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
          + f"; min h_s {summary.get('min_h_s')}, control latency p50 {summary.get('latency_ms_p50')} ms"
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
