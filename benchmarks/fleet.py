"""Fleet benchmark: N robots on H namespace hosts sharing one site map; a partition (issue 18).

    python -m benchmarks.fleet                                   # 8 robots, 50 Hz, 3 hosts, 10 min
    python -m benchmarks.fleet --robots 8 --hosts 3 --duration-s 180 --out docs/experiments/fleet/latest.json
    python -m benchmarks.fleet --robots 2 --hosts 3 --duration-s 30 --cut-at 12 --cut-s 3 --out /tmp/f.json

deploy/fleet.py generates the graph, and the supervisor (deploy/supervisor.py, in this process)
runs it per host in deploy/netns.sh namespaces (NAME-h0 the site). One monitor process per host
(`python -m benchmarks.fleet monitor`, run inside that host's namespace, a Zenoh client of its
router) records every robot's sim/state, ctrl/cmd and
sim/collision that reaches it; the monitor on h0 also sends goals through the gateway
(`POST /robots/{id}/goals`: each robot to its antipode on the start circle, then back, again
and again). At --cut-at the link of host h1 goes down (`ip link set down`) for --cut-s seconds.
--until-reached N ends the run before --duration-s once every robot has reached N goals (the h0
monitor then writes <log-dir>/monitors.stop, which the other monitors poll: the tests' short run).

Summary fields:
- collisions_robot_robot: pairs closer than both radii (centres interpolated in time from the
  merged records of every monitor, 100 Hz grid; min_pair_gap_m is the smallest gap seen);
  collisions_robot_map: sim/collision messages (the simulators' ground-truth contact check);
- goals_completed: goals reported reached;
- partition_brake_s: cut -> every robot of the cut host has a brake command (the latest over its
  robots); partition_resume_s: rejoin -> every one of them has a non-brake command again
  (the cut host's own monitor sees its robots throughout); others_ok_during_cut: the share of
  the other robots' commands during the cut that were filtered, not brakes; cut_ok_during_cut:
  the same share for the cut host's robots from 0.3 s after the cut to the rejoin (0: braking
  throughout);
- cpu_pct_by_service: CPU time over the measured window / wall time, % of one core, summed
  per role (and per process in cpu_pct_by_process); loadavg before and after.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.results import archive_previous, latest

ROOT = Path(__file__).resolve().parent.parent


# ----------------------------------------------------------------------------- monitor


def monitor(args: argparse.Namespace) -> int:
    """Record states, commands and collisions of every robot that reach this host's router."""
    import httpx

    from shared.wire.config import zenoh_config
    from shared.wire.keys import Keys
    from shared.wire.node import ServiceNode

    robots = args.robots.split(",")
    out = Path(args.out)
    lock = threading.Lock()
    rec: dict[str, Any] = {"states": {r: [] for r in robots}, "cmds": {r: [] for r in robots},
                           "collisions": [], "goals": [], "goal_status": []}
    stop_at = time.time() + args.seconds
    cfg = zenoh_config(connect=[args.connect])
    with ServiceNode(f"monitor_{args.host}", Keys(args.host, args.prefix), cfg) as node:
        for r in robots:
            k = Keys(r, args.prefix)

            def on_state(b: dict, r: str = r) -> None:
                x = b["x"]
                with lock:
                    rec["states"][r].append((float(b["t_wall"]), float(x[0]), float(x[1]), float(x[2]),
                                             int(b["stamp"]), bool(b.get("braking", False))))

            def on_cmd(b: dict, r: str = r) -> None:
                with lock:
                    rec["cmds"][r].append((time.time(), str(b.get("status", "")), int(b["stamp"])))

            def on_coll(b: dict, r: str = r) -> None:
                with lock:
                    rec["collisions"].append({"robot": r, "t_wall": time.time(), "position": list(b["position"])})

            def on_status(b: dict, r: str = r) -> None:
                if not b.get("repeat"):
                    with lock:
                        rec["goal_status"].append({"robot": r, "id": b["id"], "status": b["status"], "t": time.time()})

            node.subscribe(k.sim_state, "sim.state", on_state)
            node.subscribe(k.ctrl_cmd, "ctrl.cmd", on_cmd)
            node.subscribe(k.sim_collision, "sim.collision", on_coll)
            node.subscribe(k.ctrl_goal_status, "ctrl.goal_status", on_status)
        starts = json.loads(args.starts) if args.starts else None
        goals = json.loads(args.goals) if args.goals else None
        print("monitor: recording", flush=True)
        if args.gateway and starts and goals:
            goal_loop(args, robots, starts, goals, rec, lock, stop_at, httpx)
        stop_file = Path(args.stop_file) if args.stop_file else None
        while time.time() < stop_at and not (stop_file and stop_file.exists()):
            time.sleep(0.2)  # recording: a duration (or until the goals are in), not a wait for a peer
            if stop_file and args.until_reached > 0 and all_reached(rec, lock, robots, args.until_reached):
                stop_file.write_text(f"every robot reached {args.until_reached} goal(s)\n")
    with lock:
        out.write_text(json.dumps(rec))
    return 0


def all_reached(rec: dict[str, Any], lock: threading.Lock, robots: list[str], n: int) -> bool:
    """Has every robot reached at least n goals (the goal loop's records)?"""
    with lock:
        done = [g["robot"] for g in rec["goals"] if g.get("status") == "reached"]
    return all(done.count(r) >= n for r in robots)


def goal_loop(args: argparse.Namespace, robots: list[str], starts: list[list[float]], goals: list[list[float]],
              rec: dict[str, Any],
              lock: threading.Lock, stop_at: float, httpx: Any) -> None:
    """Each robot: its antipode, then its start, and so on; the next goal once reached (or after
    --goal-timeout-s); each in its own thread."""
    headers = {"Authorization": f"Bearer {args.token}"}

    def one(i: int, r: str) -> None:
        targets = [np.array(goals[i]), np.array(starts[i])]
        k = 0
        with httpx.Client(base_url=args.gateway, headers=headers, timeout=10.0) as c:
            while time.time() < stop_at - 1.0:
                g = targets[k % 2]
                k += 1
                try:
                    resp = c.post(f"/robots/{r}/goals", json={"position": g.tolist(), "tolerance": 0.25})
                except httpx.HTTPError as e:
                    with lock:
                        rec["goals"].append({"robot": r, "error": str(e)[:200], "t": time.time()})
                    time.sleep(1.0)
                    continue
                if resp.status_code != 201:
                    with lock:
                        rec["goals"].append({"robot": r, "error": resp.text[:200], "t": time.time()})
                    time.sleep(1.0)
                    continue
                gid = resp.json()["id"]
                t0 = time.time()
                final = None
                while time.time() < min(stop_at, t0 + args.goal_timeout_s):
                    time.sleep(0.25)  # polling the gateway's goal table
                    try:
                        st = c.get(f"/robots/{r}/goals/{gid}").json().get("status")
                    except (httpx.HTTPError, ValueError):
                        continue
                    if st in ("reached", "aborted", "canceled", "unreachable"):
                        final = st
                        break
                with lock:
                    late = final is None and time.time() >= stop_at
                    rec["goals"].append({"robot": r, "id": gid, "goal": g.tolist(),
                                         "status": final or ("unfinished" if late else "timeout"),
                                         "t_set": t0, "t_end": time.time()})

    for i, r in enumerate(robots):
        threading.Thread(target=one, args=(i, r), daemon=True).start()


# ----------------------------------------------------------------------------- analysis


def cpu_ticks(pid: int) -> float | None:
    try:
        parts = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(parts[11]) + int(parts[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def merged_states(records: list[dict[str, Any]], robots: list[str]) -> dict[str, np.ndarray]:
    out = {}
    for r in robots:
        rows: dict[int, tuple] = {}
        for rec in records:
            for s in rec["states"].get(r, []):
                rows[(int(s[4]), round(s[0], 4))] = s  # type: ignore[index]
        arr = np.array(sorted(rows.values()), dtype=np.float64) if rows else np.zeros((0, 6))
        out[r] = arr
    return out


def pair_collisions(states: dict[str, np.ndarray], radius: float, t0: float, t1: float,
                    hz: float = 100.0, max_gap_s: float = 0.1) -> tuple[int, float, int]:
    """(collision events, smallest gap, grid samples compared): centres interpolated on a grid;
    a sample counts only where both robots have records within max_gap_s."""
    grid = np.arange(t0, t1, 1.0 / hz)
    pos, valid = {}, {}
    for r, a in states.items():
        if len(a) < 2:
            continue
        t = a[:, 0]
        pos[r] = np.stack([np.interp(grid, t, a[:, k]) for k in (1, 2, 3)], axis=1)
        idx = np.clip(np.searchsorted(t, grid), 1, len(t) - 1)
        valid[r] = (grid >= t[0]) & (grid <= t[-1]) & ((t[idx] - t[idx - 1]) <= max_gap_s)
    names = sorted(pos)
    events, gap_min, compared = 0, math.inf, 0
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            ok = valid[a] & valid[b]
            if not ok.any():
                continue
            d = np.linalg.norm(pos[a] - pos[b], axis=1)[ok] - 2 * radius
            compared += int(ok.sum())
            gap_min = min(gap_min, float(d.min()))
            inside = d < 0.0
            events += int(np.sum(inside[1:] & ~inside[:-1]) + (1 if inside[0] else 0))
    return events, gap_min, compared


def first_time(cmds: list, after: float, pred: Any) -> float | None:
    for t, status, _ in cmds:
        if t >= after and pred(status):
            return float(t)
    return None


def is_brake(status: str) -> bool:
    return status.startswith("brake") or status == "safety_infeasible"


# ----------------------------------------------------------------------------- run


def wait_for_line(logs: list[Path], procs: list[subprocess.Popen[bytes]], line: str, timeout: float) -> None:
    """Until every log shows `line` (RuntimeError if its process exits first, TimeoutError after timeout)."""
    deadline = time.monotonic() + timeout
    pending = list(zip(logs, procs, strict=True))
    while pending:
        for log, p in list(pending):
            text = log.read_text(errors="replace") if log.exists() else ""
            if line in text:
                pending.remove((log, p))
            elif p.poll() is not None:
                raise RuntimeError(f"{log.name}: exited ({p.returncode}): {text[-1500:]}")
        if pending and time.monotonic() > deadline:
            raise TimeoutError(f"not ready in {timeout:.0f} s: {[log.name for log, _ in pending]}")
        time.sleep(0.2)  # polling log files for a line


def run(args: argparse.Namespace) -> dict[str, Any]:
    from deploy.fleet import generate, host_of, to_toml
    from deploy.graph import load_graph
    from deploy.hosts import netns_check
    from deploy.supervisor import Supervisor
    from shared.params import Params

    why = netns_check()
    if why is not None:
        raise SystemExit(f"benchmarks.fleet needs network namespaces: {why}")
    graph = generate(args.robots, args.hosts, netns=args.netns, rate_hz=args.rate_hz, model=args.model,
                     scene=args.scene, obs_hz=args.obs_hz, auth=getattr(args, "auth", "acl"),
                     realtime=getattr(args, "realtime", "off") == "on", planner=getattr(args, "planner", "off") == "on")
    robots = graph["fleet"]["robots"]
    log_dir = Path(args.log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    load_before = os.getloadavg()
    graph_file = log_dir / "fleet.toml"
    graph_file.write_text(to_toml(graph))
    fr = Supervisor(load_graph(graph_file, log_dir), log_dir)
    t_start = time.time()
    with fr:
        t_ready = time.time()
        pids = fr.pids()
        cpu0 = {n: cpu_ticks(p) for n, p in pids.items()}
        w0 = time.monotonic()
        mons = []
        until_reached = int(getattr(args, "until_reached", 0) or 0)
        stop_file = log_dir / "monitors.stop"
        stop_file.unlink(missing_ok=True)
        for h in graph["host"]:
            cmd = ["ip", "netns", "exec", h["netns"], sys.executable, "-m", "benchmarks.fleet", "monitor",
                   "--host", h["name"], "--connect", fr.endpoints[h["name"]], "--robots", ",".join(robots),
                   "--seconds", str(args.duration_s), "--out", str(log_dir / f"monitor_{h['name']}.json"),
                   "--goal-timeout-s", str(args.goal_timeout_s)]
            if until_reached:
                cmd += ["--stop-file", str(stop_file)]
            if h["name"] == "h0":
                cmd += ["--until-reached", str(until_reached),
                        "--gateway", "http://127.0.0.1:8080", f"--token={fr.token}",
                        "--starts", json.dumps(graph["fleet"]["starts"]),
                        "--goals", json.dumps(graph["fleet"]["goals"])]
            mons.append(subprocess.Popen(cmd, cwd=ROOT, stdout=open(log_dir / f"monitor_{h['name']}.log", "wb"),
                                         stderr=subprocess.STDOUT,
                                         env={**os.environ, **fr.env_for(f"{h['name']}.monitor")}))
        wait_for_line([log_dir / f"monitor_{h['name']}.log" for h in graph["host"]], mons, "monitor: recording", 120.0)
        t_mon = time.time()
        cut_host = "h1" if args.hosts > 1 else None
        t_cut = t_join = None
        if cut_host and args.cut_s > 0:
            time.sleep(max(0.0, t_mon + args.cut_at - time.time()))  # the schedule of the fault
            t_cut = time.time()
            fr.cut(cut_host)
            time.sleep(args.cut_s)
            t_join = time.time()
            fr.join(cut_host)
        for m in mons:
            m.wait(args.duration_s + 60)
        cpu1 = {n: cpu_ticks(p) for n, p in pids.items()}
        wall = time.monotonic() - w0
    load_after = os.getloadavg()
    records = [json.loads((log_dir / f"monitor_{h['name']}.json").read_text()) for h in graph["host"]]
    states = merged_states(records, robots)
    radius = Params().r_v
    t_end = t_mon + args.duration_s
    events, gap_min, compared = pair_collisions(states, radius, t_mon, t_end)
    coll_map = {(c["robot"], round(c["position"][0], 2), round(c["position"][1], 2))
                for rec in records for c in rec["collisions"]}
    goals = records[0]["goals"]
    reached = [g for g in goals if g.get("status") == "reached"]
    # partition: the cut host's robots as its own monitor saw them
    cut_robots = [r for i, r in enumerate(robots) if cut_host and f"h{host_of(i, args.hosts)}" == cut_host]
    other_robots = [r for r in robots if r not in cut_robots]
    brake_s = resume_s = None
    others_ok = cut_ok = None
    if t_cut is not None and t_join is not None:
        rec_cut = records[int(cut_host[1:])]  # type: ignore[index]
        bt = [first_time(rec_cut["cmds"][r], t_cut, is_brake) for r in cut_robots]
        rt = [first_time(rec_cut["cmds"][r], t_join, lambda s: not is_brake(s)) for r in cut_robots]
        brake_s = None if any(t is None for t in bt) else max(bt) - t_cut  # type: ignore[type-var, operator]
        resume_s = None if any(t is None for t in rt) else max(rt) - t_join  # type: ignore[type-var, operator]
        during = [s for r in other_robots for (t, s, _) in records[0]["cmds"][r] if t_cut <= t <= t_join]
        others_ok = (sum(not is_brake(s) for s in during) / len(during)) if during else None
        held = [s for r in cut_robots for (t, s, _) in rec_cut["cmds"][r] if t_cut + 0.3 <= t <= t_join]
        cut_ok = (sum(not is_brake(s) for s in held) / len(held)) if held else None
    cpu_proc = {n: None if cpu0[n] is None or cpu1[n] is None else round(100 * (cpu1[n] - cpu0[n]) / wall, 2)
                for n in pids}
    cpu_role: dict[str, float] = {}
    for n, v in cpu_proc.items():
        role = n.split(".", 1)[1] if "." in n else n
        cpu_role[role] = round(cpu_role.get(role, 0.0) + (v or 0.0), 2)
    n_cmds = {r: len(records[0]["cmds"][r]) for r in robots}
    statuses: dict[str, int] = {}
    for rec in records[:1]:
        for r in robots:
            for _, s, _ in rec["cmds"][r]:
                statuses[s] = statuses.get(s, 0) + 1
    rates = {r: round(len(a) / max(1e-9, (a[-1, 0] - a[0, 0])), 2) if len(a) > 1 else 0.0 for r, a in states.items()}
    summary = {
        "robots": args.robots, "rate_hz": args.rate_hz, "duration_s": args.duration_s, "hosts": args.hosts,
        "collisions_robot_robot": events, "collisions_robot_map": len(coll_map),
        "goals_completed": len(reached), "goals_sent": len(goals),
        "goals_not_reached": sum(1 for g in goals if g.get("status") not in ("reached", "unfinished", None)),
        "goals_unfinished_at_end": sum(1 for g in goals if g.get("status") == "unfinished"),
        "partition_brake_s": None if brake_s is None else round(brake_s, 3),
        "partition_resume_s": None if resume_s is None else round(resume_s, 3),
        "partition_cut_s": args.cut_s if t_cut else None, "cut_host": cut_host, "cut_robots": cut_robots,
        "others_ok_during_cut": None if others_ok is None else round(others_ok, 3),
        "cut_ok_during_cut": None if cut_ok is None else round(cut_ok, 3),  # 0: the cut side brakes throughout
        "min_pair_gap_m": None if not math.isfinite(gap_min) else round(gap_min, 4),
        "pair_samples_compared": compared,
        "state_rate_hz_by_robot": rates,
        "cpu_pct_by_service": cpu_role, "cpu_pct_total": round(sum(v or 0 for v in cpu_proc.values()), 1),
        "command_statuses": statuses,
        "loadavg_before": [round(v, 2) for v in load_before], "loadavg_after": [round(v, 2) for v in load_after],
        "startup_s": round(t_ready - t_start, 1),
        "ended_by_goals": bool(until_reached) and stop_file.exists(),  # --until-reached: before --duration-s
        "stall_kills": list(fr.stalls), "restarts": fr.restarts(),  # a false stall kill would show here
        "t_cut": t_cut, "t_join": t_join, "t_monitors": t_mon,
    }
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                            text=True).stdout.strip()
    return {"summary": summary, "cpu_pct_by_process": cpu_proc, "commands_seen_by_robot": n_cmds,
            "goals": goals,
            "config": {k: v for k, v in vars(args).items() if k not in ("func",)},
            "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version()},
            "commit": commit,
            "command": "python -m benchmarks.fleet " + " ".join(sys.argv[1:])}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "monitor":
        ap = argparse.ArgumentParser(prog="python -m benchmarks.fleet monitor")
        ap.add_argument("--host", required=True)
        ap.add_argument("--connect", required=True)
        ap.add_argument("--robots", required=True)
        ap.add_argument("--prefix", default="splatpilot")
        ap.add_argument("--seconds", type=float, required=True)
        ap.add_argument("--out", required=True)
        ap.add_argument("--gateway", default=None)
        ap.add_argument("--token", default="")
        ap.add_argument("--starts", default=None)
        ap.add_argument("--goals", default=None)
        ap.add_argument("--goal-timeout-s", type=float, default=60.0)
        ap.add_argument("--until-reached", type=int, default=0)
        ap.add_argument("--stop-file", default=None)
        return monitor(ap.parse_args(argv[1:]))
    ap = argparse.ArgumentParser(prog="python -m benchmarks.fleet", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robots", type=int, default=8)
    ap.add_argument("--hosts", type=int, default=3)
    ap.add_argument("--rate-hz", type=float, default=50.0)
    ap.add_argument("--duration-s", type=float, default=600.0)
    ap.add_argument("--cut-at", type=float, default=60.0, help="s after the monitors start")
    ap.add_argument("--cut-s", type=float, default=5.0, help="how long h1's link stays down (0: no cut)")
    ap.add_argument("--model", default="drone")
    ap.add_argument("--scene", default="stonehenge")
    ap.add_argument("--obs-hz", type=float, default=0.0)
    ap.add_argument("--goal-timeout-s", type=float, default=60.0)
    ap.add_argument("--netns", default="spf")
    ap.add_argument("--until-reached", type=int, default=0,
                    help="end the run once every robot has reached this many goals (0: run --duration-s)")
    ap.add_argument("--auth", default="acl", choices=["acl", "off"],
                    help="acl: the authenticated bus with the generated ACL (default); off: an open bus")
    ap.add_argument("--realtime", default="off", choices=["on", "off"],
                    help="the loop's processes at SCHED_FIFO where allowed (deploy.fleet.generate)")
    ap.add_argument("--planner", default="off", choices=["on", "off"],
                    help="on: the site planner, required by every controller; off: straight at the goals")
    ap.add_argument("--log-dir", default="runs/fleet")
    ap.add_argument("--out", default=str(latest("fleet")))
    args = ap.parse_args(argv)
    result = run(args)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    archive_previous(Path(args.out))
    Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result["summary"], indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
