"""Closed-loop rate and latency over Zenoh on loopback (a script, not a test).

    python -m benchmarks.loop                   # 200 Hz for 600 s, then 100 and 500 Hz for 60 s each
    python -m benchmarks.loop --quick           # 20 s at each rate (writes docs/experiments/loop/quick/latest.json)
    python -m benchmarks.loop --rates 200 --duration 120 --scene stonehenge
    python -m benchmarks.loop --quick --scene indoor_500k --out docs/experiments/loop/named/indoor_500k_quick.json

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
docs/design/loop.md). `unanswered` = states of the window for which no command arrived at all;
`stale_ticks` = ticks the simulator braked because its latest command was too old.
`cpu_percent` = CPU time of each service over the window (100 = one core), from /proc.
Writes docs/experiments/loop/latest.json (rows per rate) and prints a table.
"""

from __future__ import annotations

import argparse
import bisect
import json
import math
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
from benchmarks.results import archive_previous, latest
from shared.maps.scenes import ALL_SCENE_NAMES

ROOT = Path(__file__).resolve().parents[1]
# the controller plans every goal; the gateway takes it (HTTP, as a user sends it)
LOOP_SERVICES = "map_store,safety,simulator,controller,planner,gateway"
TOKEN = "bench-loop-token"
# topology -> (graph --set's, services): client = everyone through the router; peer = the loop's
# three link directly (the router for discovery and the rest); fused = safety and controller in
# one process (services.fused), a peer of the simulator
TOPOLOGIES: dict[str, tuple[tuple[str, ...], str]] = {
    "client": (("peers=", "loop=split"), LOOP_SERVICES),
    "peer": (("peers=simulator,safety,controller", "loop=split"), LOOP_SERVICES),
    "fused": (("peers=simulator,fused", "loop=fused"), "map_store,fused,simulator,planner,gateway"),
}


class LoopHops:
    """The loop's own hops, from the controller's 20 Hz telemetry copy (ctrl/telemetry_slow, a
    sample of every tick): state_hop_ms = the state's t_wall -> the controller's (or fused's)
    callback, over the link the loop uses; handoff_ms = callback -> tick thread awake; tick_ms = tick
    thread awake -> its command put (the terms in line or the wait for them, the QP, the shield)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.rows: list[tuple[int, float, float, float]] = []  # (stamp, state_hop_ms, handoff_ms, tick_ms)

    def on_telemetry(self, body: dict) -> None:
        hop, hand, stamp = body.get("state_hop_ms"), body.get("handoff_ms"), body.get("stamp")
        tick = body.get("tick_ms", math.nan)  # nan: a controller from before the field
        if isinstance(hop, float) and isinstance(hand, float) and isinstance(stamp, int) and isinstance(tick, float):
            with self.lock:
                self.rows.append((stamp, hop, hand, tick))

    def between(self, seq0: int, seq1: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        with self.lock:
            got = [(h, w, k) for s, h, w, k in self.rows if seq0 < s <= seq1]
        a = np.asarray(got, dtype=np.float64).reshape(-1, 3)
        return a[:, 0], a[:, 1], a[:, 2][np.isfinite(a[:, 2])]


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


def _policies(log_dir: Path) -> dict[str, str]:
    """Scheduling policy of each service's main thread (what realtime=on got from the OS)."""
    try:
        state = json.loads((log_dir / "supervisor.state.json").read_text())
    except (OSError, ValueError):
        return {}
    names = {os.SCHED_OTHER: "other", os.SCHED_FIFO: "fifo", os.SCHED_RR: "rr"}
    out = {}
    for name, svc in state.get("services", {}).items():
        try:
            out[name] = names.get(os.sched_getscheduler(int(svc["pid"])), "?")
        except (OSError, KeyError, ValueError, TypeError):
            continue
    return out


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


def _hist_percentiles(edges: np.ndarray, counts: np.ndarray) -> dict[str, float | None]:
    """p50/p90/p99 (upper edge of the bin where the CDF crosses) and max (upper edge of the
    last non-empty bin) of the simulator's command-latency histogram (10 us bins below 5 ms)."""
    n = int(counts.sum())
    if n == 0:
        return {"p50": None, "p90": None, "p99": None, "max": None}
    cdf = np.cumsum(counts) / n
    upper = edges[1:]
    out: dict[str, float | None] = {f"p{q}": round(float(upper[np.searchsorted(cdf, q / 100.0)]), 3)
                                    for q in (50, 90, 99)}
    out["max"] = round(float(upper[np.nonzero(counts)[0][-1]]), 3)
    return out


def _http(method: str, url: str, body: dict | None = None) -> tuple[int, object]:
    import urllib.error
    import urllib.request

    req = urllib.request.Request(url, method=method, data=None if body is None else json.dumps(body).encode(),
                                 headers={"Authorization": f"Bearer {TOKEN}", "Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=60) as r:
            return r.status, json.loads(r.read() or b"null")
    except urllib.error.HTTPError as e:
        return e.code, e.read().decode(errors="replace")


def _session_as(auth_dir: Path, user: str, router: str):
    """A Zenoh session of this benchmark with a graph identity (its credentials.json entry):
    `operator`, the read-only one, to watch."""
    from shared.wire.config import zenoh_config
    from shared.wire.keys import Keys
    from shared.wire.node import ServiceNode

    creds = json.loads((auth_dir / "credentials.json").read_text())["users"]
    cfg = zenoh_config(connect=[router])
    cfg.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": creds[user]}))
    return ServiceNode(f"bench_loop_{user}", Keys("r0"), cfg)


class StealSampler:
    """The machine's steal time (/proc/stat: time the hypervisor ran something else while this VM's
    vCPUs were ready to run), sampled every `period_s` in a thread: set beside the simulator's
    stalls, it tells a stall of the machine from one of ours. Jiffies of 1/USER_HZ s (10 ms here)."""

    def __init__(self, period_s: float = 0.01) -> None:
        self.period_s = period_s
        self.samples: list[tuple[float, int]] = []  # (t_wall, steal jiffies summed over the CPUs)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="steal", daemon=True)
        self.hz = os.sysconf("SC_CLK_TCK")

    @staticmethod
    def read() -> int | None:
        try:
            with open("/proc/stat") as fh:
                return int(fh.readline().split()[8])
        except (OSError, IndexError, ValueError):
            return None

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            self._sample()

    def _sample(self) -> None:
        v = self.read()
        if v is not None:
            self.samples.append((time.time(), v))

    def start(self) -> StealSampler:
        self._sample()  # a sample at the start and at the stop bracket the run
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self._sample()

    def __enter__(self) -> StealSampler:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def steal_ms(self, t0: float, t1: float) -> float | None:
        """Steal between the last sample at or before t0 and the first at or after t1 [ms]
        (the samples are in time order)."""
        times = [t for t, _ in self.samples]
        i, j = bisect.bisect_right(times, t0) - 1, bisect.bisect_left(times, t1)
        if i < 0 or j >= len(times):
            return None
        return (self.samples[j][1] - self.samples[i][1]) * 1e3 / self.hz


def stalls_beside_steal(stalls: list, steal: StealSampler, t0: float, t1: float, checks: list | None = None) -> dict:
    """The simulator's stalls in [t0, t1] (late wake-ups and overruns >= TickTimes.STALL_NOTED_MS),
    each with the steal time around it (from its start - 20 ms to its end + 20 ms) and whether one
    of the contact thread's exact checks (`checks`: (t_wall start, ms)) overlapped it (the GIL)."""
    rows = []
    for t_wall, kind, ms in stalls:
        if t0 <= t_wall <= t1:
            start = t_wall - ms / 1e3
            overlap = any(c0 < t_wall and c0 + cms / 1e3 > start for c0, cms in (checks or []))
            rows.append({"t_wall": round(t_wall, 3), "kind": kind, "ms": ms,
                         "steal_ms": steal.steal_ms(start - 0.02, t_wall + 0.02), "during_contact_check": overlap})
    with_steal = [r for r in rows if r["steal_ms"]]
    in_window = [c for c in (checks or []) if t0 <= c[0] <= t1]
    return {"stalls": rows, "n_stalls": len(rows), "n_stalls_with_steal": len(with_steal),
            "n_stalls_during_contact_check": sum(r["during_contact_check"] for r in rows),
            "contact_checks_ge_1ms": len(in_window),
            "contact_check_ms_total": round(sum(c[1] for c in in_window), 1),
            "steal_ms_total": steal.steal_ms(t0, t1)}


def run_rate(rate_hz: float, duration_s: float, scene: str, log_dir: Path, warmup_s: float = 3.0,
             topology: str = "client", realtime: str = "on", probe_s: float = 10.0) -> dict:
    from shared.maps.scenes import antipodal_pairs, make_scene

    starts, goals = antipodal_pairs(make_scene(scene), 1)
    start, goal = starts[0], goals[0]
    log_dir.mkdir(parents=True, exist_ok=True)
    out_path = log_dir / "supervisor.out"
    sets, services = TOPOLOGIES[topology]
    cmd = [sys.executable, "-m", "deploy.supervisor", str(ROOT / "deploy" / "graph.toml"), "--log-dir", str(log_dir),
           "--only", services, "--set", f"scene={scene}", "--set", f"rate_hz={rate_hz:g}",
           "--set", "start=" + ",".join(f"{v:.4f}" for v in start), "--set", "model=double_integrator",
           "--set", "gateway_port=0", "--set", f"realtime={realtime}", *(a for kv in sets for a in ("--set", kv))]
    env = {k: v for k, v in os.environ.items() if not k.startswith("SPLATPILOT_")}
    env["SPLATPILOT_TOKEN"] = TOKEN
    t_up = time.monotonic()
    with open(out_path, "wb") as out:
        sup = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    try:
        text = _wait(lambda: (t := out_path.read_text(errors="replace")) and "services alive" in t and t, 300,
                     "the graph to come up", sup)
        router = re.search(r"router (tcp/[0-9.]+:[0-9]+)", text).group(1)
        print(f"loop: {rate_hz:g} Hz {topology}: graph up in {time.monotonic() - t_up:.0f} s (router {router})",
              flush=True)
        probe = Probe()
        auth_dir = log_dir / "zenoh-auth"
        port = int(json.loads((log_dir / "supervisor.state.json").read_text())["vars"]["gateway_port"])
        with _session_as(auth_dir, "operator", router) as node:
            k = node.keys
            probe_subs = [node.subscribe(k.sim_state, "sim.state", probe.on_state),
                          node.subscribe(k.ctrl_cmd, "ctrl.cmd", probe.on_cmd)]
            hops = LoopHops()  # 20 Hz: kept for the whole window
            node.subscribe(k.ctrl_telemetry_slow, "ctrl.telemetry", hops.on_telemetry)
            summary = node.get(k.map_query, "map.query", {"op": "summary"}, timeout=5.0)
            n_splats = int(summary[0]["n_splats"]) if summary and summary[0].get("ok") else None
            code, reply = _http("POST", f"http://127.0.0.1:{port}/goals",
                                {"position": goal.tolist(), "tolerance": 0.3})
            if code not in (200, 201, 202):
                raise RuntimeError(f"the gateway did not take the goal: HTTP {code} {reply}")
            _wait(lambda: probe.cmd_status.get("ok", 0) >= rate_hz, 90, "filtered commands flowing", sup)
            time.sleep(warmup_s)  # warm-up of a benchmark (caches, JIT-free but allocator and routes)

            def sim_control(op: str) -> dict:
                got = node.get(k.sim_status, "sim.status", {"op": op}, timeout=2.0)
                if not got or not got[0].get("ok"):
                    raise RuntimeError(f"no simulator {op}: {got}")
                return got[0]

            load0 = os.getloadavg()[0]
            cpu0 = _cpu_seconds(log_dir)
            policies = _policies(log_dir)
            s0, h0 = sim_control("status"), sim_control("latency")
            steal = StealSampler().start()
            tw0 = time.time()
            probe.start()
            t0 = time.monotonic()
            next_print = t0 + 30
            probe_until = t0 + min(probe_s, duration_s)
            while (left := duration_s - (time.monotonic() - t0)) > 0:
                time.sleep(max(0.0, min(left, 1.0, probe_until - time.monotonic())) if probe_subs else min(left, 1.0))
                if probe_subs and time.monotonic() >= probe_until:
                    # the probe (every state and command, through the router, decoded here) is this
                    # benchmark's own load on 2 cores: it measures the hop in the first probe_s, then leaves
                    for sub in probe_subs:
                        sub.undeclare()
                    probe_subs = []
                if time.monotonic() >= next_print:
                    print(f"loop: {rate_hz:g} Hz: {time.monotonic() - t0:.0f}/{duration_s:.0f} s", flush=True)
                    next_print += 30
                if sup.poll() is not None:
                    raise RuntimeError(f"the supervisor exited (rc={sup.returncode}) during the run")
            s1, h1 = sim_control("status"), sim_control("latency")
            tw1 = time.time()
            steal.stop()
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
    probe_lat = np.array([(crecv[s] - wall[s]) * 1e3 for s in stamps if s in crecv])
    hop = np.array([(srecv[s] - wall[s]) * 1e3 for s in stamps])
    ticks = int(s1["ticks"] - s0["ticks"])
    counts = np.asarray(h1["counts"], dtype=np.int64) - np.asarray(h0["counts"], dtype=np.int64)
    sim_lat = _hist_percentiles(np.asarray(h1["edges_ms"], dtype=np.float64), counts)
    answered = int(counts.sum())
    edges = np.asarray(h1["edges_ms"], dtype=np.float64)
    sim_busy, sim_late, cmd_hop = (_hist_percentiles(edges, np.asarray(h1[k], dtype=np.int64) - np.asarray(h0[k]))
                                   for k in ("busy_counts", "late_counts", "hop_counts"))
    loop_hop, handoff, tick = hops.between(int(s0["seq"]), int(s1["seq"]))

    def pct(a: np.ndarray, q: float) -> float | None:
        return round(float(np.percentile(a, q)), 4) if a.size else None

    return {
        "topology": topology, "realtime": realtime, "sched_policy": policies,
        "rate_hz": rate_hz, "duration_s": round(duration_s, 1), "ticks": ticks,
        "missed_ticks": int(s1["missed_ticks"] - s0["missed_ticks"]),
        "latency_ms_p50": sim_lat["p50"], "latency_ms_p99": sim_lat["p99"],
        "latency_ms_p90": sim_lat["p90"], "latency_ms_max": sim_lat["max"],
        "n_splats": n_splats,
        "sim_tick_busy_ms": sim_busy, "sim_wake_late_ms": sim_late,
        "achieved_hz": round(ticks / duration_s, 2),
        "states_published": int(s1["seq"] - s0["seq"]), "commands_answering": answered,
        # >= 0: the answer to the state just before the window can land inside it (counted, a -1)
        "unanswered": max(0, int(s1["seq"] - s0["seq"]) - answered),
        "stale_ticks": int(s1["stale_ticks"] - s0["stale_ticks"]),
        "state_hop_router_ms_p50": pct(hop, 50), "state_hop_router_ms_p99": pct(hop, 99),
        # the loop's own links (peer for fused and peer, the router for client), the whole window
        "state_hop_ms_p50": pct(loop_hop, 50), "state_hop_ms_p99": pct(loop_hop, 99),
        "state_hop_samples": int(loop_hop.size),
        "handoff_ms_p50": pct(handoff, 50), "handoff_ms_p99": pct(handoff, 99),
        "tick_ms_p50": pct(tick, 50), "tick_ms_p99": pct(tick, 99),
        "cmd_hop_ms_p50": cmd_hop["p50"], "cmd_hop_ms_p99": cmd_hop["p99"],
        "probe_latency_ms_p50": pct(probe_lat, 50), "probe_latency_ms_p99": pct(probe_lat, 99),
        "probe_window_s": round(min(probe_s, duration_s), 1),  # state hop, probe latency and cmd_status: its first s
        "cmd_status": cstatus, "collided": bool(s1.get("collided")),
        "cpu_percent": {n: round(100 * (cpu1[n] - cpu0[n]) / t_window, 1) for n in cpu1 if n in cpu0},
        "loadavg_1min": [round(load0, 2), round(load1, 2)],
        "machine_stalls": stalls_beside_steal(h1.get("stalls", []), steal, tw0, tw1, h1.get("contact_checks", [])),
    }


def table(rows: list[dict]) -> str:
    cols = [("topology", "topology"), ("realtime", "rt"), ("rate_hz", "rate Hz"), ("duration_s", "dur s"),
            ("ticks", "ticks"), ("missed_ticks", "missed"),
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
    ap.add_argument("--scene", default="adirondacks", choices=ALL_SCENE_NAMES, metavar="SCENE",
                    help="the scene (default adirondacks, ~508K splats); the robot inside a scan: indoor_100k, "
                         "indoor_500k, indoor_2m (shared.maps.scenes.indoor: room 0 to room 1 through a doorway)")
    ap.add_argument("--warmup", type=float, default=3.0, help="seconds of flowing commands before measuring")
    ap.add_argument("--probe-s", type=float, default=10.0,
                    help="the hop probe listens for the first this many seconds of each window, then leaves "
                         "(its subscriptions load the router and this process)")
    ap.add_argument("--floor-n", type=int, default=3000,
                    help="round trips of Zenoh's own ping-pong (benchmarks.pingpong, client and peer) run first, "
                         "alone, as the floor the loop's hops are set against; 0 skips it")
    ap.add_argument(
        "--out", default=None, help="JSON path (default docs/experiments/loop/latest.json, quick/ with --quick)"
    )
    ap.add_argument("--log-dir", default=None, help="where the graphs' logs go (default: a temporary folder)")
    ap.add_argument("--topologies", default="fused,peer,client",
                    help="comma-separated, of: fused (safety + controller in one process, a peer of the simulator), "
                         "peer (simulator, safety, controller linked directly; the router for discovery and the "
                         "rest), client (everyone through the router)")
    ap.add_argument("--realtime", default="on",
                    help="comma-separated, of: on (the loop's processes SCHED_FIFO, the graph's default where the OS "
                         "allows it), off (normal scheduling); each is run for every topology")
    a = ap.parse_args(argv)
    realtimes = [r.strip() for r in a.realtime.split(",") if r.strip()]
    if not realtimes or any(r not in ("on", "off") for r in realtimes):
        ap.error(f"--realtime {a.realtime!r}: expected on, off or on,off")
    topologies = [t.strip() for t in a.topologies.split(",") if t.strip()]
    if not topologies or any(t not in TOPOLOGIES for t in topologies):
        ap.error(f"--topologies {a.topologies!r}: expected some of {', '.join(TOPOLOGIES)}")
    rates = [float(r) for r in a.rates.split(",") if r.strip()]
    durations = [20.0] * len(rates) if a.quick else [a.duration] + [a.short] * (len(rates) - 1)
    out = Path(a.out) if a.out else latest("loop", quick=a.quick)
    log_root = Path(a.log_dir) if a.log_dir else Path(tempfile.mkdtemp(prefix="splatpilot-loop-"))
    print(f"loop: rates {rates}, durations {durations} s, scene {a.scene}, logs in {log_root}", flush=True)
    floor_rows = []
    if a.floor_n > 0:
        from benchmarks.pingpong import floor

        floor_rows = floor(["client", "peer"], a.floor_n, 200.0)
    one_way = {r["topology"]: r["one_way_ms_p50"] for r in floor_rows}
    rows = []
    for rate, dur in zip(rates, durations):
        for topology in topologies:
            for rt in realtimes:
                row = run_rate(rate, dur, a.scene, log_root / f"{rate:g}hz-{topology}-rt{rt}",
                               warmup_s=a.warmup, topology=topology, realtime=rt, probe_s=a.probe_s)
                link = "client" if topology == "client" else "peer"  # the link the loop's state takes
                if one_way.get(link) and row["state_hop_ms_p50"] is not None:
                    row["state_hop_over_floor_p50"] = round(row["state_hop_ms_p50"] / one_way[link], 2)
                    row["floor_link"] = link
                rows.append(row)
            print(table(rows[-1:]), flush=True)
    doc = {"machine": machine(), "commit": RUN_COMMIT, "scene": a.scene, "quick": a.quick,
           "method": "latency as the simulator sees it: receipt of the first ctrl.cmd answering a state minus "
                     "that state's t_wall (sim.control 'latency' histogram, 10 us bins); missed ticks from "
                     "sim.control status; state_hop_router = sim.state to a client probe through the router, "
                     "in the first probe_window_s of the window, after which the probe unsubscribes "
                     "(see docs/design/loop.md); state_hop = sim.state t_wall to the controller's callback over the "
                     "loop's own link, cmd_hop = ctrl.cmd t_wall to the simulator's receipt, handoff = callback "
                     "to tick thread (ctrl/telemetry_slow and the simulator's histogram, the whole window); "
                     "floor = benchmarks.pingpong one-way, run first, alone",
           "floor": floor_rows, "rows": rows}
    out.parent.mkdir(parents=True, exist_ok=True)
    archive_previous(out)
    out.write_text(json.dumps(doc, indent=2) + "\n")
    print(table(rows))
    print(f"loop: wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
