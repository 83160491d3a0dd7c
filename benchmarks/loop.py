"""Closed-loop rate and latency over Zenoh on loopback (a script, not a test).

    python -m benchmarks.loop                   # 200 Hz for 600 s, then 100 and 500 Hz for 60 s each
    python -m benchmarks.loop --quick           # 20 s at each rate (writes docs/results/loop_quick.json)
    python -m benchmarks.loop --rates 200 --duration 120 --scene stonehenge

For each rate a fresh graph is started through deploy/supervisor.py with only the loop's
services (--only map_store,safety,simulator,controller: no gateway, no recorder), the
scene (default adirondacks, ~508K splats) loaded in the map store, the safety service and
the simulator, and --set rate_hz=<rate>. The robot starts on the scene's start circle and
is sent (ctrl.goal) across it, so the safety barrier is evaluated along a real path.

Measured by a probe (this process, a Zenoh client of the same router) subscribing
sim.state and ctrl.cmd:
  latency of a tick = receipt of the ctrl.cmd carrying stamp k  -  t_wall of sim.state k
(t_wall is the simulator's time.time() just before it publishes the state; same host,
same clock). It covers state -> router -> safety -> router -> controller (waits for the
terms, QP) -> router -> probe: the probe stands in for the simulator, which receives the
command over the same router hop at about the same moment.
Missed ticks come from the simulator itself: the "sim.control" {"op": "status"} query,
read at the start and the end of the measurement window; `missed_ticks` counts control
periods whose deadline had already passed when the loop came back to wait (see
docs/loop.md). `unanswered` = states of the window for which no command arrived at all;
`stale_ticks` = ticks the simulator braked because its latest command was too old.
`cpu_percent` = CPU time of each service over the window (100 = one core), from /proc.
Writes docs/results/loop.json (rows per rate) and prints a table.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from benchmarks.provenance import RUN_COMMIT, machine

ROOT = Path(__file__).resolve().parents[1]
LOOP_SERVICES = "map_store,safety,simulator,controller"


class Probe:
    """Receipt times of states and commands, by stamp (Zenoh threads write, lock-guarded)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.recording = False
        self.state_wall: dict[int, float] = {}  # stamp -> the simulator's t_wall
        self.state_recv: dict[int, float] = {}  # stamp -> probe receipt time
        self.cmd_recv: dict[int, float] = {}  # stamp -> probe receipt time of its command
        self.cmd_status: dict[str, int] = {}
        self.n_cmds = 0

    def on_state(self, body: dict) -> None:
        now = time.time()
        if self.recording:
            with self.lock:
                s = int(body["stamp"])
                self.state_wall[s] = float(body.get("t_wall", now))
                self.state_recv[s] = now

    def on_cmd(self, body: dict) -> None:
        now = time.time()
        with self.lock:
            self.n_cmds += 1
            st = str(body.get("status"))
            self.cmd_status[st] = self.cmd_status.get(st, 0) + 1
            if self.recording:
                self.cmd_recv.setdefault(int(body["stamp"]), now)

    def start(self) -> None:
        with self.lock:
            self.state_wall.clear()
            self.state_recv.clear()
            self.cmd_recv.clear()
            self.cmd_status.clear()
            self.recording = True

    def stop(self) -> tuple[dict, dict, dict, dict]:
        with self.lock:
            self.recording = False
            return dict(self.state_wall), dict(self.state_recv), dict(self.cmd_recv), dict(self.cmd_status)


def _cpu_seconds(log_dir: Path) -> dict[str, float]:
    """CPU time (user + system) [s] of each service of the graph, from /proc/<pid>/stat."""
    try:
        state = json.loads((log_dir / "supervisor.state.json").read_text())
    except (OSError, ValueError):
        return {}
    tick = os.sysconf("SC_CLK_TCK")
    out = {}
    for name, svc in state.get("services", {}).items():
        try:
            fields = Path(f"/proc/{svc['pid']}/stat").read_text().rsplit(")", 1)[1].split()
            out[name] = (int(fields[11]) + int(fields[12])) / tick  # utime, stime
        except (OSError, KeyError, IndexError, ValueError, TypeError):
            continue
    return out


def _wait(pred, timeout: float, what: str, proc: subprocess.Popen | None = None, interval: float = 0.1):
    deadline = time.monotonic() + timeout
    while True:
        v = pred()
        if v:
            return v
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"the supervisor exited (rc={proc.returncode}) while waiting for {what}")
        if time.monotonic() > deadline:
            raise RuntimeError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(interval)


def run_rate(rate_hz: float, duration_s: float, scene: str, log_dir: Path, warmup_s: float = 3.0) -> dict:
    from shared.maps.scenes import antipodal_pairs, make_scene
    from shared.wire.config import zenoh_config
    from shared.wire.keys import Keys
    from shared.wire.node import ServiceNode

    starts, goals = antipodal_pairs(make_scene(scene), 1)
    start, goal = starts[0], goals[0]
    log_dir.mkdir(parents=True, exist_ok=True)
    out_path = log_dir / "supervisor.out"
    cmd = [sys.executable, "-m", "deploy.supervisor", str(ROOT / "deploy" / "graph.toml"), "--log-dir", str(log_dir),
           "--only", LOOP_SERVICES, "--set", f"scene={scene}", "--set", f"rate_hz={rate_hz:g}",
           "--set", "start=" + ",".join(f"{v:.4f}" for v in start), "--set", "model=double_integrator"]
    env = {k: v for k, v in os.environ.items() if not k.startswith("SPLATPILOT_")}
    t_up = time.monotonic()
    with open(out_path, "wb") as out:
        sup = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    try:
        text = _wait(lambda: (t := out_path.read_text(errors="replace")) and "services alive" in t and t, 300,
                     "the graph to come up", sup)
        router = re.search(r"router (tcp/[0-9.]+:[0-9]+)", text).group(1)
        print(f"loop: {rate_hz:g} Hz: graph up in {time.monotonic() - t_up:.0f} s (router {router})", flush=True)
        probe = Probe()
        with ServiceNode("bench_loop", Keys("r0"), zenoh_config(connect=[router])) as node:
            k = node.keys
            node.subscribe(k.sim_state, "sim.state", probe.on_state)
            node.subscribe(k.ctrl_cmd, "ctrl.cmd", probe.on_cmd)
            summary = node.get(k.map_query, "map.query", {"op": "summary"}, timeout=5.0)
            n_splats = int(summary[0]["n_splats"]) if summary and summary[0].get("ok") else None
            reply = node.get(k.ctrl_goal, "ctrl.goal", {"op": "set", "id": "bench", "position": goal.tolist(),
                                                        "heading": None, "tolerance": 0.3}, timeout=5.0)
            if not reply or not reply[0].get("ok"):
                raise RuntimeError(f"the controller did not take the goal: {reply}")
            _wait(lambda: probe.cmd_status.get("ok", 0) >= rate_hz, 60, "filtered commands flowing", sup)
            time.sleep(warmup_s)  # warm-up of a benchmark (caches, JIT-free but allocator and routes)

            def sim_status() -> dict:
                got = node.get(k.sim_control, "sim.control", {"op": "status"}, timeout=2.0)
                if not got or not got[0].get("ok"):
                    raise RuntimeError(f"no simulator status: {got}")
                return got[0]

            load0 = os.getloadavg()[0]
            cpu0 = _cpu_seconds(log_dir)
            s0 = sim_status()
            probe.start()
            t0 = time.monotonic()
            next_print = t0 + 30
            while (left := duration_s - (time.monotonic() - t0)) > 0:
                time.sleep(min(left, 1.0))
                if time.monotonic() >= next_print:
                    print(f"loop: {rate_hz:g} Hz: {time.monotonic() - t0:.0f}/{duration_s:.0f} s", flush=True)
                    next_print += 30
                if sup.poll() is not None:
                    raise RuntimeError(f"the supervisor exited (rc={sup.returncode}) during the run")
            s1 = sim_status()
            t_window = time.monotonic() - t0
            cpu1 = _cpu_seconds(log_dir)
            wall, srecv, crecv, cstatus = probe.stop()
            load1 = os.getloadavg()[0]
    finally:
        sup.send_signal(signal.SIGINT)
        try:
            sup.wait(60)
        except subprocess.TimeoutExpired:
            sup.kill()
            sup.wait(10)
    stamps = sorted(s for s in wall if s0["seq"] < s <= s1["seq"])
    lat = np.array([(crecv[s] - wall[s]) * 1e3 for s in stamps if s in crecv])
    hop = np.array([(srecv[s] - wall[s]) * 1e3 for s in stamps])
    ticks = int(s1["ticks"] - s0["ticks"])

    def pct(a: np.ndarray, q: float) -> float | None:
        return round(float(np.percentile(a, q)), 4) if a.size else None

    return {
        "rate_hz": rate_hz, "duration_s": round(duration_s, 1), "ticks": ticks,
        "missed_ticks": int(s1["missed_ticks"] - s0["missed_ticks"]),
        "latency_ms_p50": pct(lat, 50), "latency_ms_p99": pct(lat, 99),
        "latency_ms_p90": pct(lat, 90), "latency_ms_max": round(float(lat.max()), 4) if lat.size else None,
        "n_splats": n_splats,
        "achieved_hz": round(ticks / duration_s, 2),
        "states_seen": len(stamps), "commands_matched": int(lat.size),
        "unanswered": len(stamps) - int(lat.size),
        "stale_ticks": int(s1["stale_ticks"] - s0["stale_ticks"]),
        "state_hop_ms_p50": pct(hop, 50), "state_hop_ms_p99": pct(hop, 99),
        "cmd_status": cstatus, "collided": bool(s1.get("collided")),
        "cpu_percent": {n: round(100 * (cpu1[n] - cpu0[n]) / t_window, 1) for n in cpu1 if n in cpu0},
        "loadavg_1min": [round(load0, 2), round(load1, 2)],
    }


def table(rows: list[dict]) -> str:
    cols = [("rate_hz", "rate Hz"), ("duration_s", "dur s"), ("ticks", "ticks"), ("missed_ticks", "missed"),
            ("unanswered", "unanswered"), ("stale_ticks", "stale"), ("latency_ms_p50", "p50 ms"),
            ("latency_ms_p99", "p99 ms"), ("latency_ms_max", "max ms"), ("n_splats", "splats")]
    head = "| " + " | ".join(c[1] for c in cols) + " |"
    sep = "|" + "|".join("---" for _ in cols) + "|"
    body = ["| " + " | ".join("-" if r.get(c) is None else f"{r[c]:g}" if isinstance(r[c], float) else str(r[c])
                              for c, _ in cols) + " |" for r in rows]
    return "\n".join([head, sep, *body])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.loop", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rates", default="200,100,500", help="comma-separated rates [Hz]; the first one is the long run")
    ap.add_argument("--duration", type=float, default=600.0, help="duration of the first rate's run [s]")
    ap.add_argument("--short", type=float, default=60.0, help="duration of the other rates' runs [s]")
    ap.add_argument("--quick", action="store_true", help="20 s at every rate")
    ap.add_argument("--scene", default="adirondacks")
    ap.add_argument("--warmup", type=float, default=3.0, help="seconds of flowing commands before measuring")
    ap.add_argument(
        "--out", default=None, help="JSON path (default docs/results/loop.json, loop_quick.json with --quick)"
    )
    ap.add_argument("--log-dir", default=None, help="where the graphs' logs go (default: a temporary folder)")
    a = ap.parse_args(argv)
    rates = [float(r) for r in a.rates.split(",") if r.strip()]
    durations = [20.0] * len(rates) if a.quick else [a.duration] + [a.short] * (len(rates) - 1)
    out = Path(a.out) if a.out else ROOT / "docs" / "results" / ("loop_quick.json" if a.quick else "loop.json")
    log_root = Path(a.log_dir) if a.log_dir else Path(tempfile.mkdtemp(prefix="splatpilot-loop-"))
    print(f"loop: rates {rates}, durations {durations} s, scene {a.scene}, logs in {log_root}", flush=True)
    rows = []
    for rate, dur in zip(rates, durations):
        rows.append(run_rate(rate, dur, a.scene, log_root / f"{rate:g}hz", warmup_s=a.warmup))
        print(table(rows[-1:]), flush=True)
    doc = {"machine": machine(), "commit": RUN_COMMIT, "scene": a.scene, "quick": a.quick,
           "method": "probe: ctrl.cmd receipt minus sim.state t_wall, same host; missed ticks from "
                     "sim.control status (see docs/loop.md)", "rows": rows}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=2) + "\n")
    print(table(rows))
    print(f"loop: wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
