"""The operator commands of the `splatpilot` CLI: up, down, goal, cancel, params, status,
bench. They talk to a running gateway over its HTTP API (and its /telemetry WebSocket for
`goal --wait`), with the gateway's own token; where the gateway is: services.cli.client.
`record` is services.cli.recording.

Exit codes: 0 ok; 1 failure (gateway unreachable, goal aborted, a service down, a
benchmark failed); 2 usage or input errors (a bad parameter, a bad token, bad arguments);
78 (shared.osutil.EXIT_CONFIG) when `up` found a configuration error.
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
from pathlib import Path
from typing import Any

from services.cli.client import CliError, Target, fail_http, pid_alive, read_state, request, state_path
from services.cli.paths import ROOT, STATE_NAME
from services.cli.scene_args import load_scene, map_sets, start_goal
from shared.osutil import EXIT_CONFIG, atomic_write, free_port

# ----------------------------------------------------------------------------- up / down


def cmd_up(graph: str, log_dir: str, port: int, scene: str | None, sets: list[str], token: str | None,
           detach: bool, timeout: float, ply: str | None = None, scale: float = 1.0,
           translate: tuple[float, float, float] | None = None) -> int:
    log_dir_p = Path(log_dir).resolve()
    log_dir_p.mkdir(parents=True, exist_ok=True)
    sf = log_dir_p / STATE_NAME
    old = read_state(str(sf))
    if old and old.get("_running"):
        raise CliError(f"a graph from {sf} is already running (supervisor pid {old['supervisor_pid']}, "
                       f"{old['url']}); stop it with `splatpilot down --state {sf}` or use another --log-dir", 1)
    if port == 0:
        port = free_port()
    token = token or os.environ.get("SPLATPILOT_TOKEN") or secrets.token_urlsafe(18)
    cmd = [sys.executable, "-m", "deploy.supervisor", graph, "--log-dir", str(log_dir_p),
           "--set", f"gateway_port={port}"]
    if scene:
        cmd += ["--set", f"scene={scene}"]
    for s in sets:
        if "=" not in s:
            raise CliError(f"--set {s!r}: expected KEY=VALUE", 2)
    suggested_goal = None
    if scene or ply:  # start (unless --set start=...) and a suggested goal from the map: its start circle
        try:
            start, suggested_goal = start_goal(load_scene(scene, ply, scale, translate))
        except (OSError, ValueError) as e:
            raise CliError(f"{'--ply ' + ply if ply else '--scene ' + str(scene)}: {e}", 2) from None
        if not any(s.split("=", 1)[0].strip() == "start" for s in sets):
            cmd += ["--set", "start=" + ",".join(f"{v:g}" for v in start)]
        for kv in map_sets(ply, scale, translate):
            cmd += ["--set", kv]
    for s in sets:
        cmd += ["--set", s]
    env = dict(os.environ, SPLATPILOT_TOKEN=token)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    out_path = log_dir_p / "supervisor.out"
    out = open(out_path, "ab")
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                            start_new_session=detach)
    out.close()
    url = f"http://127.0.0.1:{port}"
    print(f"up: starting the graph {graph} (logs in {log_dir_p})", flush=True)
    deadline = time.monotonic() + timeout
    start_size = 0
    while True:
        text = out_path.read_text(errors="replace")[start_size:]
        if "services alive" in text:
            break
        if proc.poll() is not None or time.monotonic() > deadline:
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
                proc.wait(30)
            lines = text.splitlines()
            cause = [i for i, line in enumerate(lines) if "configuration error" in line]
            # a configuration error (exit EXIT_CONFIG): the supervisor printed the service's last log lines
            tail = "\n".join(lines[cause[0]:cause[0] + 16] if cause else lines[-15:])
            raise CliError(
                f"the graph did not come up ({f'exited rc={proc.returncode}' if proc.returncode else 'timed out'});"
                f" see {log_dir_p}/supervisor.log and the service logs there. "
                f"{'The cause' if cause else 'Last lines'}:\n{tail}",
                proc.returncode if proc.returncode == EXIT_CONFIG else 1,
            )
        time.sleep(0.2)  # polling the supervisor's output, with a deadline
    state = {"url": url, "token": token, "supervisor_pid": proc.pid, "log_dir": str(log_dir_p), "graph": graph,
             "dashboard": url + "/", "started": time.time()}
    atomic_write(sf, lambda f: f.write(json.dumps(state, indent=1).encode()), mode=0o600)
    print("up: all services alive")
    print(f"gateway:   {url}")
    print(f"dashboard: {url}/")
    print(f"token:     {token}")
    print(f"state:     {sf}  (other splatpilot commands read the URL and token from it)")
    shown = _shown(sf)
    if suggested_goal is not None:
        hint = "" if sf == state_path().resolve() else f" --state {shown}"
        print(f"try:       splatpilot goal {' '.join(f'{v:g}' for v in suggested_goal)} --wait{hint}"
              "  (across the map's start circle)")
    if detach:
        print(f"up: running in the background (supervisor pid {proc.pid}); stop it with `splatpilot down"
              + ("" if sf == state_path().resolve() else f" --state {shown}") + "`", flush=True)
        return 0
    print("up: Ctrl-C stops the graph", flush=True)
    try:
        rc = proc.wait()
    except KeyboardInterrupt:
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(60)
    with_suppress_unlink(sf)
    print(f"up: the graph stopped (rc={rc})")
    return 0 if rc == 0 else 1


def _shown(path: Path) -> Path:
    """The path relative to the working directory when it is below it (as a user would type it)."""
    try:
        return path.relative_to(Path.cwd().resolve())
    except ValueError:
        return path


def with_suppress_unlink(path: Path) -> None:
    try:
        path.unlink()
    except OSError:
        pass


def cmd_down(state_file: str | None, timeout: float = 60.0) -> int:
    state = read_state(state_file)
    if state is None:
        raise CliError(f"no state file at {state_path(state_file)}: nothing started by `splatpilot up` here "
                       f"(pass --state PATH)", 1)
    pid = int(state.get("supervisor_pid") or 0)
    if not state["_running"]:
        with_suppress_unlink(Path(state["_path"]))
        print(f"down: the supervisor (pid {pid}) is not running; removed {state['_path']}")
        return 0
    os.kill(pid, signal.SIGINT)
    deadline = time.monotonic() + timeout
    while pid_alive(pid) and time.monotonic() < deadline:
        try:  # our child when `up` ran in this process (tests); reap it
            if os.waitpid(pid, os.WNOHANG)[0] == pid:
                break
        except ChildProcessError:
            pass
        time.sleep(0.1)  # waiting for the supervisor to stop its services, with a deadline
    if pid_alive(pid):
        raise CliError(f"the supervisor (pid {pid}) did not stop in {timeout:.0f} s; see {state['log_dir']}", 1)
    with_suppress_unlink(Path(state["_path"]))
    print(f"down: stopped the graph (supervisor pid {pid})")
    return 0


# ----------------------------------------------------------------------------- goal


def _bar(frac: float, n: int = 30) -> str:
    k = int(round(max(0.0, min(1.0, frac)) * n))
    return "#" * k + "." * (n - k)


def cmd_goal(t: Target, xyz: list[float], tolerance: float, heading: float | None, wait: bool, timeout: float) -> int:
    if not all(math.isfinite(v) for v in xyz):
        raise CliError("X Y Z must be finite numbers", 2)
    body: dict = {"position": xyz, "tolerance": tolerance}
    if heading is not None:
        body["heading"] = heading
    status, reply = request(t, "POST", "/goals", body, auth=True)
    if status != 201:
        if status == 503:
            raise CliError("no controller answered the gateway (HTTP 503); check `splatpilot status`", 1)
        raise fail_http(status, reply, "goal")
    gid = reply["id"]  # type: ignore[index]
    print(f"goal {gid}: {reply['status']} -> {xyz} (tolerance {tolerance} m)")  # type: ignore[index]
    if not wait:
        return 0
    return wait_goal(t, gid, xyz, timeout)


def wait_goal(t: Target, gid: str, xyz: list[float], timeout: float) -> int:
    from websockets.sync.client import connect as ws_connect

    ws_url = re.sub(r"^http", "ws", t.url) + "/telemetry"
    d0 = dist = None
    h_s = None
    status = "active"
    t0 = time.monotonic()
    last_poll = 0.0
    tty = sys.stderr.isatty()
    last_print = 0.0
    try:
        with ws_connect(ws_url, open_timeout=5) as ws:
            while time.monotonic() - t0 < timeout:
                try:
                    rec = json.loads(ws.recv(timeout=0.25))
                except TimeoutError:
                    rec = None
                if rec and rec.get("topic") == "ctrl.telemetry":
                    b = rec["body"]
                    x = b.get("x") or []
                    if len(x) >= 3:
                        dist = math.dist(x[:3], xyz)
                        d0 = d0 if d0 is not None else max(dist, 1e-6)
                        h_s = b.get("h_s")
                    if b.get("goal_id") == gid and b.get("goal_status") in ("reached", "aborted", "canceled"):
                        status = b["goal_status"]
                now = time.monotonic()
                if now - last_poll > 0.5 or status != "active":
                    last_poll = now
                    code, g = request(t, "GET", f"/goals/{gid}")
                    if code == 200:
                        status = g["status"]  # type: ignore[index]
                if dist is not None and (tty and now - last_print > 0.1 or now - last_print > 2.0):
                    last_print = now
                    frac = 1.0 - dist / d0 if d0 else 0.0
                    hs = "-" if h_s is None else f"{h_s:+.3f}"
                    head, tail = ("\r", "   ") if tty else ("", "\n")
                    sys.stderr.write(f"{head}goal [{_bar(frac)}] {dist:5.2f} m to go  h_s={hs} m  {status}{tail}")
                    sys.stderr.flush()
                if status != "active":
                    break
    except KeyboardInterrupt:
        sys.stderr.write("\n")
        raise CliError(f"goal {gid}: stopped waiting; it is still active (cancel it with `splatpilot cancel {gid}`)",
                       1) from None
    except OSError as e:
        raise CliError(f"goal {gid}: lost the telemetry WebSocket at {ws_url}: {e}", 1) from None
    if tty:
        sys.stderr.write("\n")
    code, g = request(t, "GET", f"/goals/{gid}")
    rec = g if code == 200 and isinstance(g, dict) else {"status": status}
    elapsed = time.monotonic() - t0
    if rec["status"] == "reached":
        print(f"goal {gid}: reached in {elapsed:.1f} s")
        return 0
    if rec["status"] == "active":
        print(f"goal {gid}: still active after {timeout:.0f} s (cancel it with `splatpilot cancel {gid}`)")
        return 1
    print(f"goal {gid}: {rec['status']}" + (f" ({rec.get('reason')})" if rec.get("reason") else ""))
    return 1


def robot_goal(t: Target, robot: str, xyz: list[float], tolerance: float, heading: float | None,
               wait: bool, timeout: float) -> int:
    """`goal --robot ID`: POST /robots/{id}/goals; with --wait, poll its status until it ends."""
    if not all(math.isfinite(v) for v in xyz):
        raise CliError("X Y Z must be finite numbers", 2)
    if not robot or any(c in robot for c in "/*?#$ ") or robot.startswith("@"):
        raise CliError(f"--robot: {robot!r} is not a robot id", 2)
    body: dict[str, Any] = {"position": xyz, "tolerance": tolerance}
    if heading is not None:
        body["heading"] = heading
    status, reply = request(t, "POST", f"/robots/{robot}/goals", body, auth=True)
    if status != 201:
        if status == 503:
            raise CliError(f"the controller of {robot} did not answer the gateway (HTTP 503)", 1)
        raise fail_http(status, reply, "goal")
    gid = reply["id"]
    print(f"goal {gid} of {robot}: {reply['status']} -> {xyz} (tolerance {tolerance} m)")
    if not wait:
        return 0
    t0 = time.monotonic()
    st = reply["status"]
    while time.monotonic() - t0 < timeout:
        time.sleep(0.5)  # polling the gateway's goal table
        code, rec = request(t, "GET", f"/robots/{robot}/goals/{gid}")
        if code == 200 and isinstance(rec, dict):
            st = rec.get("status", st)
            if st in ("reached", "aborted", "canceled", "unreachable"):
                print(f"goal {gid} of {robot}: {st} {rec.get('reason') or ''}".rstrip())
                return 0 if st == "reached" else 1
    print(f"goal {gid} of {robot}: still {st} after {timeout:g} s", file=sys.stderr)
    return 1


def cmd_cancel(t: Target, gid: str | None) -> int:
    if gid is None:
        code, goals = request(t, "GET", "/goals")
        active = [g for g in goals or [] if g.get("status") in ("pending", "active")] if code == 200 else []  # type: ignore[union-attr]
        if not active:
            print("cancel: no active goal")
            return 0
        gid = active[-1]["id"]
    code, reply = request(t, "DELETE", f"/goals/{gid}", auth=True)
    if code != 200:
        raise fail_http(code, reply, f"cancel {gid}")
    print(f"goal {gid}: {reply['status']}")  # type: ignore[index]
    return 0


# ----------------------------------------------------------------------------- params


def _parse_value(text: str) -> object:
    try:
        return json.loads(text)
    except ValueError:
        return text  # a bare word: a string choice (perception=soft)


def cmd_params(t: Target, assignments: list[str]) -> int:
    from shared.params import SPEC_BY_NAME

    if not assignments:
        code, body = request(t, "GET", "/params")
        if code != 200:
            raise fail_http(code, body, "params")
        print(f"params version {body['version']}:")  # type: ignore[index]
        for name, value in body["params"].items():  # type: ignore[index]
            spec = SPEC_BY_NAME.get(name)
            unit = f" [{spec.unit}]" if spec and spec.unit else ""
            mark = "" if spec is None or value == spec.default else f"   (default {spec.default})"
            print(f"  {name} = {value!r}{unit}{mark}")
        return 0
    changes: dict[str, object] = {}
    for a in assignments:
        name, sep, raw = a.partition("=")
        if not sep or not name.strip():
            raise CliError(f"{a!r} is not NAME=VALUE (e.g. `splatpilot params eps=0.9 perception=hard`)", 2)
        changes[name.strip()] = _parse_value(raw.strip())
    code, body = request(t, "PATCH", "/params", changes, auth=True)
    if code == 422:
        lines = []
        for d in (body or {}).get("detail", []):  # type: ignore[union-attr]
            spec = SPEC_BY_NAME.get(str(d.get("field")))
            hint = ""
            if spec is not None:
                if spec.choices:
                    hint = f" (one of {list(spec.choices)})"
                elif spec.lo is not None or spec.hi is not None:
                    hint = f" ({spec.kind.__name__} in [{spec.lo}, {spec.hi}]{' ' + spec.unit if spec.unit else ''})"
            elif d.get("field") not in (None, "body"):
                hint = " (unknown parameter; `splatpilot params` lists them)"
            lines.append(f"  {d.get('field')}: {d.get('error')}{hint}")
        raise CliError("not applied (all or nothing):\n" + "\n".join(lines), 2)
    if code != 200:
        raise fail_http(code, body, "params")
    print(f"params version {body['version']}: " + ", ".join(f"{k}={body['params'][k]!r}" for k in changes))  # type: ignore[index]
    return 0


# ----------------------------------------------------------------------------- status


def cmd_status(t: Target, as_json: bool) -> int:
    code, h = request(t, "GET", "/health")
    if code != 200:
        raise fail_http(code, h, "status")
    assert isinstance(h, dict)
    if as_json:
        print(json.dumps(h, indent=1))
    services = {n: s for n, s in h["services"].items() if n != "supervisor"}
    down = sorted(n for n, s in services.items() if not s["alive"])
    if not as_json:
        print(f"gateway {t.url} (via {t.source}): up {h['gateway']['uptime_s']:.0f} s, robot {h['gateway']['robot']}, "
              f"params v{h['params_version']}, map v{h['map_version']}")
        for n, s in sorted(services.items()):
            print(f"  {'up  ' if s['alive'] else 'DOWN'} {n}")
    if down:
        print(f"status: {len(down)} service(s) down: {', '.join(down)} (their logs are in the graph's log dir)",
              file=sys.stderr)
        return 1
    return 0


# ----------------------------------------------------------------------------- bench


def bench_names() -> list[str]:
    return sorted(p.stem for p in (ROOT / "benchmarks").glob("*.py") if not p.stem.startswith("_"))


def cmd_bench(name: str | None, args: list[str]) -> int:
    names = bench_names()
    if name is None:
        raise CliError(f"which benchmark? available: {', '.join(names)} (`splatpilot bench NAME [ARGS ...]`)", 2)
    if name not in names:
        raise CliError(f"no benchmark {name!r}; available: {', '.join(names)}", 2)
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    print(f"bench: python -m benchmarks.{name} {' '.join(args)}", flush=True)
    rc = subprocess.call([sys.executable, "-m", f"benchmarks.{name}", *args], cwd=ROOT, env=env)
    return 0 if rc == 0 else (2 if rc == 2 else 1)
