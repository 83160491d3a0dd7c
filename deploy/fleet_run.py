"""The fleet runner: starts a fleet graph (deploy/fleet.py) on its hosts, restarts, partitions.

`FleetRun` (the benchmark and the tests use it; `python -m deploy.fleet run`) starts the
routers, then the services (`ip netns exec` for a namespace host), waits until each has printed
"ready", and stops them all (SIGINT, then SIGKILL) at the end. `cut(host)` / `join(host)` set
that host's link down / up (a partition; netns hosts only, deploy/netns.sh).

A service that exits while the run is up is restarted at once with the same command and
credentials (at most MAX_RESTARTS times; never after EXIT_CONFIG, a configuration error). A
simulator resumes its last state (`--state-file`), a controller its goal (`--state-dir`), both
under the run's log directory.

Stall rules: one watchdog per host (deploy/watchdog.py, in that host's namespace, a client of its
router as `<host>.watchdog`) applies the services' `stall` tables from their heartbeats; FleetRun
reads its verdicts and SIGKILLs the process it started ("stalled: <reason>" in the service's
log), and the restart above brings it back.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from deploy.fleet_bus import ROUTER_LEASE_MS, identity, new_zid, router_config, watchdog_roots, write_fleet_auth
from shared.osutil import EXIT_CONFIG, free_port

ROOT = Path(__file__).resolve().parent.parent
NETNS_SH = ROOT / "deploy" / "netns.sh"


def netns_check() -> str | None:
    """None when deploy/netns.sh can create namespaces here, else why not."""
    if sys.platform != "linux":
        return f"network namespaces need Linux (this is {sys.platform})"
    try:
        r = subprocess.run(["bash", str(NETNS_SH), "check"], capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired) as e:
        return f"deploy/netns.sh check failed: {e}"
    return None if r.returncode == 0 else (r.stdout.strip() or r.stderr.strip() or "netns.sh check failed")


@dataclass
class Proc:
    name: str
    host: str
    popen: subprocess.Popen[bytes]
    log: Path
    cmd: list[str] = field(default_factory=list)  # how it was started (for a restart)
    env: dict[str, str] = field(default_factory=dict)
    restarts: int = 0
    reports: bool = False  # its stdout comes through FleetRun (a watchdog's verdicts), copied to its log


def realtime_allowed() -> bool:
    """Whether this process may give threads SCHED_FIFO (root, CAP_SYS_NICE or an rtprio limit)."""
    if not hasattr(os, "sched_setscheduler"):
        return False
    ok = [False]

    def probe() -> None:  # a throwaway thread, so this process's own policy never changes
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
            ok[0] = True
        except OSError:
            pass

    t = threading.Thread(target=probe)
    t.start()
    t.join()
    return ok[0]


STALL_LINE = "watchdog: stalled "  # a watchdog's verdict: "watchdog: stalled <service> pid=<pid>: <reason>"
MAX_RESTARTS = 5  # per service and run; then it stays down (and its robot brakes: no terms or no commands)


@dataclass
class FleetRun:
    """Start a fleet graph (routers, then services), stop it; cut and rejoin a host's link."""
    graph: dict[str, Any]
    log_dir: Path
    python: str = sys.executable
    make_netns: bool = True  # create the namespaces with deploy/netns.sh (and remove them at the end)
    procs: list[Proc] = field(default_factory=list)
    endpoints: dict[str, str] = field(default_factory=dict)
    token: str = field(default_factory=lambda: secrets.token_urlsafe(18))  # the gateway's bearer token
    users: dict[str, str] = field(default_factory=dict)  # {username: password} of this run (auth = "acl")
    restart: bool = True  # restart a service that exits while the run is up (not the routers)
    stalls: list[dict[str, Any]] = field(default_factory=list)  # the watchdogs' verdicts acted on
    _netns_made: bool = False
    _realtime: bool | None = None  # whether SCHED_FIFO may be given (asked once)
    _stopping: threading.Event = field(default_factory=threading.Event)
    _watcher: threading.Thread | None = None
    _lock: threading.Lock = field(default_factory=threading.Lock)  # a restart vs. a stall kill of one proc

    @property
    def auth_dir(self) -> Path | None:
        return self.log_dir / "zenoh-auth" if self.graph["fleet"].get("auth", "off") == "acl" else None

    def env_for(self, username: str) -> dict[str, str]:
        """The environment that makes a session authenticate as `username` ({} on an open bus)."""
        if self.auth_dir is None:
            return {}
        if username not in self.users:
            raise KeyError(f"no bus identity {username!r} in this run")
        return {"SPLATPILOT_ZENOH_USER": username, "SPLATPILOT_ZENOH_PASSWORD": self.users[username]}

    @property
    def netns(self) -> str:
        return str(self.graph["fleet"].get("netns", ""))

    def _host(self, name: str) -> dict[str, Any]:
        return next(h for h in self.graph["host"] if h["name"] == name)

    def _spawn(self, name: str, host: dict[str, Any], argv: list[str], env: dict[str, str],
               reports: bool = False, rt_priority: int = 0) -> Proc:
        if rt_priority and self._realtime_ok():  # its threads inherit it; a restart runs the same command
            argv = ["chrt", "--fifo", str(int(rt_priority)), *argv]
        cmd = (["ip", "netns", "exec", host["netns"]] if host["netns"] else []) + argv
        proc = Proc(name, host["name"], self._popen(cmd, env, self.log_dir / f"{name}.log", reports),
                    self.log_dir / f"{name}.log", cmd, env, reports=reports)
        if reports:
            self._read_reports(proc)
        self.procs.append(proc)
        return proc

    def _realtime_ok(self) -> bool:
        if self._realtime is None:
            self._realtime = realtime_allowed() and shutil.which("chrt") is not None
            if not self._realtime:
                print("fleet: real-time scheduling refused here (needs root, CAP_SYS_NICE or `ulimit -r`, and "
                      "chrt): the loop runs at normal priority", file=sys.stderr, flush=True)
        return self._realtime

    def _popen(self, cmd: list[str], env: dict[str, str], log: Path, reports: bool) -> subprocess.Popen[bytes]:
        """Start cmd with its output appended to log (or, `reports`, to a pipe that _read_reports copies there)."""
        run_env = {**os.environ, **env}
        if reports:
            return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, cwd=ROOT, env=run_env,
                                    start_new_session=True)
        with open(log, "ab") as fh:  # the child keeps its own descriptor
            return subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, cwd=ROOT, env=run_env,
                                    start_new_session=True)

    def _read_reports(self, proc: Proc) -> None:
        """A thread copying a watchdog's output to its log and acting on each stall verdict in it."""
        popen = proc.popen

        def read() -> None:
            assert popen.stdout is not None
            with open(proc.log, "ab") as fh:
                for raw in popen.stdout:  # until the watchdog exits (EOF)
                    fh.write(raw)
                    fh.flush()
                    line = raw.decode(errors="replace").strip()
                    if line.startswith(STALL_LINE):
                        self._on_stall(line, time.monotonic())

        threading.Thread(target=read, daemon=True, name=f"fleet-{proc.name}").start()

    def _on_stall(self, line: str, at: float) -> None:
        """`watchdog: stalled <service> pid=<pid>: <reason>`: SIGKILL that process if it is still the
        one this run started (a stopped process never handles SIGTERM); _watch restarts it."""
        head, _, reason = line[len(STALL_LINE):].partition(": ")
        name, _, pid_s = head.partition(" pid=")
        with self._lock:
            p = next((p for p in self.procs if p.name == name and not p.reports), None)
            if (self._stopping.is_set() or p is None or not pid_s.isdigit() or p.popen.pid != int(pid_s)
                    or p.popen.poll() is not None):
                return  # the run stops, an unknown service, or a process that already exited (restarted meanwhile)
            with open(p.log, "ab") as fh:
                fh.write(f"\nfleet: {name} pid={pid_s} stalled: {reason}; killing it\n".encode())
            try:
                os.killpg(p.popen.pid, signal.SIGKILL)
            except ProcessLookupError:
                return
            self.stalls.append({"service": name, "pid": int(pid_s), "reason": reason, "at": at})

    def _watchdog_rules(self, host: str) -> Path:
        """watchdog.<host>.json: the stall rules of the host's services, the roots it hears (deploy/watchdog.py)."""
        f = self.graph["fleet"]
        spec = {"prefix": f["prefix"], "site": f["site"], "host": host, "roots": watchdog_roots(self.graph, host),
                "services": {s["name"]: {"robot": s["robot"], "stall": s["stall"]} for s in self.graph["service"]
                             if s["host"] == host and s.get("stall")}}
        path = self.log_dir / f"watchdog.{host}.json"
        path.write_text(json.dumps(spec, indent=1))
        return path

    def _watch(self, services: list[Proc], period_s: float = 0.2) -> None:
        """Restart a service (or a watchdog) that exits while the run is up (a stall kill included):
        at once, with the same command and credentials, at most MAX_RESTARTS times; never one that
        exited with EXIT_CONFIG (a configuration error). The controllers and the site safety service restart with
        nothing to resume: a robot brakes while its loop is down (no terms, or no commands: the
        simulator's own brake)."""
        while not self._stopping.wait(period_s):  # polling child exits: Popen offers no wait on several
            for p in services:
                with self._lock:
                    rc = p.popen.poll()
                    if rc is None or self._stopping.is_set() or rc == EXIT_CONFIG or p.restarts >= MAX_RESTARTS:
                        continue
                    with open(p.log, "ab") as fh:
                        fh.write(f"\nfleet: {p.name} exited ({rc}); restart {p.restarts + 1}\n".encode())
                    p.popen = self._popen(p.cmd, p.env, p.log, p.reports)
                    p.restarts += 1
                if p.reports:
                    self._read_reports(p)

    def start(self, ready_timeout_s: float = 180.0) -> None:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        if self.netns and self.make_netns:
            n = len(self.graph["host"])
            subprocess.run(["bash", str(NETNS_SH), "down", str(n), self.netns], check=False, capture_output=True)
            subprocess.run(["bash", str(NETNS_SH), "up", str(n), self.netns], check=True, capture_output=True)
            self._netns_made = True
        for h in self.graph["host"]:
            port = int(h["port"]) or free_port()
            self.endpoints[h["name"]] = f"tcp/{h['address']}:{port}"
        base_env = {"PYTHONUNBUFFERED": "1", "SPLATPILOT_MAP_DIR": "", "SPLATPILOT_TOKEN": self.token}
        zids = {h["name"]: new_zid() for h in self.graph["host"]}
        for h in self.graph["host"]:
            (self.log_dir / f"zenoh-router.{h['name']}.json5").write_text(router_config(ROUTER_LEASE_MS,
                                                                                         zids[h["name"]]))
        auth_args: list[str] = []
        if self.auth_dir is not None:  # fresh per run; every router reads the one directory (one machine)
            self.users = write_fleet_auth(self.graph, self.auth_dir, zids)
            auth_args = ["--auth-dir", str(self.auth_dir)]
        for h in self.graph["host"]:  # routers: h0 first, the others link to theirs
            env = dict(base_env)
            if h.get("link"):
                env["SPLATPILOT_ZENOH_CONNECT"] = self.endpoints[h["link"]]
            self._spawn(f"{h['name']}.router", h, [self.python, "-m", "services.router", "--listen",
                                                    self.endpoints[h["name"]], "--robot", h["name"],
                                                    "--prefix", self.graph["fleet"]["prefix"],
                                                    "--zenoh-config",
                                                    str(self.log_dir / f"zenoh-router.{h['name']}.json5"),
                                                    *auth_args], env,
                        rt_priority=int(self.graph["fleet"].get("router_rt_priority", 0)))
        self.wait_ready([p for p in self.procs], "router: listening", 30.0)
        for stale in [*self.log_dir.glob("*.simulator.state"), *self.log_dir.glob("*.controller")]:
            # what an earlier run in this directory left: a restart resumes, a new run starts fresh
            shutil.rmtree(stale) if stale.is_dir() else stale.unlink()
        started = []
        for s in self.graph["service"]:
            h = self._host(s["host"])
            fill = {"connect": self.endpoints[h["name"]], "address": h["address"],
                    "log_dir": str(self.log_dir.resolve())}
            args = [str(a).format(**fill) for a in s["args"]]
            started.append(self._spawn(s["name"], h, [self.python, "-m", s["module"], *args],
                                       {**base_env, **self.env_for(identity(s))},
                                       rt_priority=int(s.get("rt_priority", 0))))
        self.wait_ready(started, None, ready_timeout_s)
        if self.restart:  # stall kills need the restart to bring the service back
            dogs = [self._spawn(f"{h['name']}.watchdog", h,
                                [self.python, "-m", "deploy.watchdog", "--connect", self.endpoints[h["name"]],
                                 "--rules", str(self._watchdog_rules(h["name"]).resolve()), "--host", h["name"]],
                                {**base_env, **self.env_for(f"{h['name']}.watchdog")}, reports=True)
                    for h in self.graph["host"]]
            self.wait_ready(dogs, "watchdog: ready", 60.0)
            self._watcher = threading.Thread(target=self._watch, args=(started + dogs,), daemon=True,
                                             name="fleet-watch")
            self._watcher.start()

    def restarts(self) -> dict[str, int]:
        return {p.name: p.restarts for p in self.procs if p.restarts}

    def wait_ready(self, procs: list[Proc], marker: str | None, timeout: float) -> None:
        """Until every proc's log shows its ready line ("<service>: ready", or `marker`)."""
        deadline = time.monotonic() + timeout
        pending = list(procs)
        while pending:
            for p in list(pending):
                text = p.log.read_text(errors="replace") if p.log.exists() else ""
                want = marker or ("gateway: listening" if p.name == "gateway" else "ready")
                if want in text:
                    pending.remove(p)
                elif p.popen.poll() is not None:
                    raise RuntimeError(f"{p.name} exited ({p.popen.returncode}): {text[-1500:]}")
            if pending and time.monotonic() > deadline:
                raise TimeoutError(f"not ready in {timeout:.0f} s: {[p.name for p in pending]}")
            time.sleep(0.2)  # polling log files for a line: no bus to wait on yet

    def gateway_url(self) -> str | None:
        p = next((p for p in self.procs if p.name == "gateway"), None)
        if p is None:
            return None
        for line in p.log.read_text(errors="replace").splitlines():
            if "gateway: listening on " in line:
                return line.split("gateway: listening on ", 1)[1].split()[0]
        return None

    def link(self, host: str, up: bool) -> None:
        """ip link set down/up the host's link (netns hosts only)."""
        h = self._host(host)
        if not h["netns"]:
            raise RuntimeError("cut/join need netns hosts (write --netns NAME)")
        subprocess.run(["ip", "-n", h["netns"], "link", "set", "eth0", "up" if up else "down"], check=True)

    def cut(self, host: str) -> None:
        self.link(host, False)

    def join(self, host: str) -> None:
        self.link(host, True)

    def pids(self) -> dict[str, int]:
        return {p.name: p.popen.pid for p in self.procs}

    def stop(self, grace_s: float = 5.0) -> None:
        self._stopping.set()
        if self._watcher is not None:
            self._watcher.join(5.0)
        for p in reversed(self.procs):
            if p.popen.poll() is None:
                try:
                    os.killpg(p.popen.pid, signal.SIGINT)
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + grace_s
        for p in self.procs:
            try:
                p.popen.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(p.popen.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                p.popen.wait(5)
        if self._netns_made:
            subprocess.run(["bash", str(NETNS_SH), "down", str(len(self.graph["host"])), self.netns],
                           check=False, capture_output=True)
            self._netns_made = False

    def __enter__(self) -> FleetRun:
        try:
            self.start()
        except BaseException:
            self.stop()
            raise
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stop()

