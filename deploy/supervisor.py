"""The supervisor: runs the process graph described by one TOML file.

    python -m deploy.supervisor deploy/graph.toml --log-dir runs/logs [--only a,b] [--set key=value ...]

1. Starts the Zenoh router (`python -m services.router`, unless `[zenoh] router = false`)
   on `[zenoh] listen` (port 0: a free loopback port, passed to every service as
   {zenoh_connect} and $SPLATPILOT_ZENOH_CONNECT).
2. Starts every `[[service]]` (or those named by --only) and waits, per service, until its
   liveliness token `<prefix>/<robot>/alive/<name>` appears (deadline `alive_timeout_s`);
   then prints "supervisor: all N services alive (router <endpoint>)" on stdout.
3. Restarts a service that exits (policy "always", or "on-failure" for a non-zero exit),
   that misses its alive deadline, or whose token stays lost for `lost_kill_s` while it
   runs (hung), with exponential backoff (initial_s doubling to max_s) and at most
   `max_restarts` restarts in a row (reset once it has stayed alive for max_s); the first
   restart of a service that had stayed alive for max_s is immediate (a one-off fault).
   Progress-based health: every service publishes a heartbeat `health/<name>` with its loop
   counters (ServiceNode). A service with a `stall` rule that stops making progress is
   SIGKILLed at once and restarted ("stalled" in supervisor.log): no heartbeat for `after_s`
   while the others' arrive (SIGSTOPped, or its interpreter blocked), or its `input` key
   still arriving (another service's heartbeat shows it published) while its `output` key
   has not grown for `after_s` (a handler stuck); before its first output since a start the
   deadline is `startup_s`. The verdicts are shared/wire/stall.py's StallWatch (the fleet's per-host
   watchdogs use the same one).
   A service that exits with EXIT_CONFIG (78, a configuration error: unknown scene, missing
   file, bad arguments) is not restarted: the supervisor prints the last lines of its log,
   stops the graph and exits 78.
4. On SIGINT/SIGTERM: SIGINT to every service, then the router; SIGTERM after
   `stop_grace_s`, SIGKILL 2 s later. Exits 0.

One log per service in the log dir (`<name>.log`, appended across restarts), the
supervisor's own events in `supervisor.log` (and stderr), and the live state in
`supervisor.state.json` (router endpoint, vars, each service's pid/state/restarts).

The graph file, its records (ServiceSpec, Graph) and its loader are deploy/graph.py (the format:
deploy/schema.py, `python -m deploy.graph schema`); the run's credentials and ACL are
deploy/credentials.py. This module holds the processes: Child, Supervisor and the entry point.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

from deploy.credentials import write_run_credentials
from deploy.graph import ROOT, ROUTER, Graph, GraphError, ServiceSpec, load_graph
from deploy.spawn import Scheduler, drop_spare, service_env, set_nice, start_spare, take_spare
from shared.osutil import EXIT_CONFIG, atomic_write
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode
from shared.wire.stall import StallWatch

CONFIG_ERROR_LINES = 12  # log lines printed with a configuration error (EXIT_CONFIG: never restarted)

log = logging.getLogger("splatpilot.supervisor")


# ----------------------------------------------------------------------------- processes


@dataclass
class Child:
    spec: ServiceSpec
    popen: subprocess.Popen | None = None
    log_fh: BinaryIO | None = None
    state: str = "pending"  # pending starting alive backoff exited failed stopped
    starts: int = 0
    failures: int = 0  # consecutive, for the backoff and max_restarts
    token: bool = False
    started_at: float = 0.0
    alive_since: float | None = None
    lost_since: float | None = None
    next_start: float = 0.0
    kill_at: float | None = None  # escalate to SIGKILL at this time
    kill_reason: str | None = None
    last_rc: int | None = None
    stalls: int = 0
    spare: subprocess.Popen | None = None  # a warm spare waiting for "go" on its stdin (spec.spare)
    env: dict[str, str] = field(default_factory=dict)  # the environment of its last start (and its spare's)

    @property
    def running(self) -> bool:
        return self.popen is not None and self.popen.poll() is None


class Supervisor:
    def __init__(self, graph: Graph, log_dir: str | Path) -> None:
        self.graph = graph
        self.log_dir = Path(log_dir)
        self.children = {s.name: Child(s) for s in graph.services}
        self.events: queue.Queue[tuple[str, bool]] = queue.Queue()
        self.health: queue.Queue[tuple[float, dict[str, Any]]] = queue.Queue()
        self.stall = StallWatch(ignore=("supervisor", os.getpid()))  # heartbeats -> stall verdicts
        self.fatal_rc: int | None = None  # a configuration error: stop the graph, exit with this
        self.ready_printed = False
        self.node: Any = None
        self.credentials: dict[str, str] = {}
        self.sched = Scheduler()  # SCHED_FIFO for the loop's processes (until the OS refuses once)

    # -- state and logs
    def _write_state(self) -> None:
        state = {
            "graph": str(self.graph.path), "router": self.graph.endpoint, "robot": self.graph.robot,
            "vars": self.graph.vars, "supervisor_pid": os.getpid(),
            "services": {n: {"pid": c.popen.pid if c.popen else None, "state": c.state, "starts": c.starts,
                             "alive": c.token, "last_rc": c.last_rc, "stalls": c.stalls,
                             "spare_pid": c.spare.pid if c.spare is not None else None}
                         for n, c in self.children.items()},
        }
        text = json.dumps(state, indent=1).encode()

        def write(f: BinaryIO) -> None:
            f.write(text)

        atomic_write(self.log_dir / "supervisor.state.json", write)

    def _start(self, c: Child, now: float) -> None:
        spec = c.spec
        c.starts += 1
        if c.log_fh is None:
            c.log_fh = open(self.log_dir / f"{spec.name}.log", "ab")
        c.log_fh.write(f"--- supervisor: start #{c.starts} at {time.strftime('%Y-%m-%d %H:%M:%S')}: "
                       f"{' '.join(spec.command)}\n".encode())
        c.log_fh.flush()
        env = service_env(self.graph, spec, self.log_dir, self.credentials)
        how = ""
        spare, c.spare = c.spare, None
        c.popen = take_spare(spare, spec, self.sched)
        if c.popen is not None:
            how = ", from its warm spare"
        else:
            try:
                c.popen = subprocess.Popen(spec.command, cwd=ROOT, env=env, stdout=c.log_fh,
                                           stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True)
            except OSError as e:
                log.error("supervisor: %s could not start: %s", spec.name, e)
                c.popen = None
                self._after_exit(c, now, rc=127)
                return
            set_nice(c.popen, spec)
            self.sched.realtime(c.popen.pid, spec)
        c.state, c.token, c.started_at = "starting", False, now
        c.alive_since = c.lost_since = c.kill_at = c.kill_reason = None
        c.env = env
        log.info("supervisor: started %s pid=%d (start #%d%s)", spec.name, c.popen.pid, c.starts, how)

    def _kill(self, c: Child, reason: str, now: float) -> None:
        if c.running and c.kill_at is None:
            log.warning("supervisor: %s pid=%d %s; terminating", c.spec.name, c.popen.pid, reason)  # type: ignore[union-attr]
            c.kill_reason = reason
            c.popen.terminate()  # type: ignore[union-attr]
            c.kill_at = now + 2.0

    def _stalled(self, c: Child, reason: str, now: float) -> None:
        """SIGKILL at once (a stopped process never handles SIGTERM); restarted by _after_exit."""
        if not c.running or c.kill_reason is not None:
            return
        c.stalls += 1
        log.warning("supervisor: %s pid=%d stalled: %s; killing it", c.spec.name, c.popen.pid, reason)  # type: ignore[union-attr]
        c.kill_reason = f"stalled: {reason}"
        c.popen.kill()  # type: ignore[union-attr]
        c.kill_at = now + 3600.0

    def _log_tail(self, name: str, n: int = CONFIG_ERROR_LINES) -> list[str]:
        """The last n lines of <name>.log since its last start (the supervisor's own start line left out)."""
        try:
            lines = (self.log_dir / f"{name}.log").read_text(errors="replace").splitlines()
        except OSError:
            return []
        starts = [i for i, line in enumerate(lines) if line.startswith("--- supervisor: start #")]
        lines = lines[starts[-1] + 1:] if starts else lines
        return lines[-n:]

    def _after_exit(self, c: Child, now: float, rc: int) -> None:
        spec = c.spec
        c.last_rc, c.token = rc, False
        was_alive_for = now - c.alive_since if c.alive_since is not None else 0.0
        if rc == EXIT_CONFIG and not c.kill_reason:
            c.state = "config_error"
            tail = self._log_tail(spec.name)
            log.error("supervisor: %s exited with a configuration error (rc=%d): not restarted; the last lines of "
                      "%s:\n%s", spec.name, rc, self.log_dir / f"{spec.name}.log",
                      "\n".join(f"  | {line}" for line in tail) or "  | (empty)")
            self.fatal_rc = EXIT_CONFIG
            return
        if c.kill_reason:
            what = f"killed ({c.kill_reason}) rc={rc}"
        elif rc == 0:
            what = "exited rc=0"
        else:
            what = f"crashed rc={rc}"
        log.warning("supervisor: %s %s after %.1f s", spec.name, what, now - c.started_at)
        failed = rc != 0 or c.kill_reason is not None
        c.failures = 0 if was_alive_for >= spec.backoff.max_s else c.failures
        wants = spec.restart == "always" or (spec.restart == "on-failure" and failed)
        if not wants:
            c.state = "exited"
            log.info("supervisor: %s not restarted (policy %s)", spec.name, spec.restart)
            return
        c.failures += 1
        if c.failures > spec.max_restarts:
            c.state = "failed"
            log.error("supervisor: %s gave up after %d restarts in a row", spec.name, spec.max_restarts)
            return
        delay = spec.backoff.restart_delay(c.failures, was_alive_for)
        c.state, c.next_start = "backoff", now + delay
        log.info("supervisor: restarting %s in %.2f s (restart %d/%d)", spec.name, delay, c.failures,
                 spec.max_restarts)

    # -- the loop
    def _on_alive(self, service: str, alive: bool) -> None:  # Zenoh thread
        self.events.put((service, alive))

    def _handle_events(self, now: float) -> bool:
        changed = False
        while True:
            try:
                name, up = self.events.get_nowait()
            except queue.Empty:
                return changed
            c = self.children.get(name)
            if c is None:
                continue
            changed = True
            c.token = up
            if up and c.state == "starting" and c.running:
                c.state, c.alive_since = "alive", now
                log.info("supervisor: %s alive after %.2f s (pid=%d)", name, now - c.started_at, c.popen.pid)  # type: ignore[union-attr]
                if c.spec.spare and c.spare is None:  # once alive: a start (or a config error) never waits on it
                    c.spare = start_spare(c.spec, c.env, c.log_fh)
            elif up and c.state == "alive":
                if c.lost_since is not None:
                    log.info("supervisor: %s liveliness back after %.2f s", name, now - c.lost_since)
                c.lost_since = None
            elif not up and c.state == "alive" and c.running:
                c.lost_since = now
                log.warning("supervisor: %s lost its liveliness token (process still running)", name)

    def _on_health(self, body: dict[str, Any]) -> None:  # Zenoh thread
        self.health.put((time.monotonic(), body))

    def _handle_health(self) -> None:
        while True:
            try:
                at, body = self.health.get_nowait()
            except queue.Empty:
                return
            c = self.children.get(str(body.get("service")))
            pid = c.popen.pid if c is not None and c.popen is not None else None
            rule = c.spec.stall if c is not None else None
            self.stall.heartbeat(at, body, pid, rule.output if rule is not None else None)

    def _check_stall(self, c: Child, now: float) -> None:
        rule = c.spec.stall
        if (rule is None or c.state != "alive" or c.alive_since is None or c.kill_reason is not None
                or c.popen is None):
            return
        reason = self.stall.verdict(c.spec.name, c.popen.pid, rule, c.alive_since, now)
        if reason is not None:
            self._stalled(c, reason, now)

    def _tick(self, now: float) -> bool:
        changed = self._handle_events(now)
        self._handle_health()
        for c in self.children.values():
            spec = c.spec
            if c.popen is not None and c.state in ("starting", "alive"):
                rc = c.popen.poll()
                if rc is not None:
                    self._after_exit(c, now, rc)
                    changed = True
                    continue
                if c.kill_at is not None and now >= c.kill_at:
                    c.popen.kill()
                    c.kill_at = now + 3600.0
                elif c.state == "starting" and now - c.started_at > spec.alive_timeout_s:
                    self._kill(c, f"not alive after {spec.alive_timeout_s:.1f} s", now)
                elif c.state == "alive" and c.lost_since is not None and now - c.lost_since > self.graph.lost_kill_s:
                    self._kill(c, f"liveliness lost for {self.graph.lost_kill_s:.1f} s", now)
                else:
                    self._check_stall(c, now)
            elif c.state == "backoff" and now >= c.next_start:
                self._start(c, now)
                changed = True
        if not self.ready_printed and all(c.state == "alive" for c in self.children.values()):
            self.ready_printed = True
            self._write_state()  # the state file says alive before the line does
            n = sum(1 for name in self.children if name != ROUTER)
            print(f"supervisor: all {n} services alive (router {self.graph.endpoint})", flush=True)
            log.info("supervisor: all %d services alive", n)
        return changed

    def run(self, stop: threading.Event) -> int:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        now = time.monotonic()
        keys = Keys(self.graph.robot, self.graph.prefix)
        router = self.children.get(ROUTER)
        try:
            if self.graph.auth_dir is not None:
                self.credentials = write_run_credentials(self.graph)
                log.info("supervisor: bus auth %s, credentials in %s (0600)", self.graph.auth, self.graph.auth_dir)
            if router is not None:
                self._start(router, now)
            self._write_state()
            cfg = zenoh_config(connect=[self.graph.endpoint], mode="client",
                               connect_timeout_ms=int(max(self.graph.alive_timeout_s, 1.0) * 1000))
            if "supervisor" in self.credentials:
                cfg.insert_json5("transport/auth/usrpwd", json.dumps(
                    {"user": "supervisor", "password": self.credentials["supervisor"]}))
            self.node = ServiceNode("supervisor", keys, cfg, logger=log)
            self.node.open()  # waits for the router (retrying) up to the connect timeout
            self.node.watch_alive(self._on_alive)
            self.node.watch_health(self._on_health)
            self.node.announce()
            for c in self.children.values():
                if c.state == "pending":
                    self._start(c, time.monotonic())
            self._write_state()
            while not stop.is_set():
                if self._tick(time.monotonic()):
                    self._write_state()
                if self.fatal_rc is not None:
                    log.error("supervisor: stopping the graph after a configuration error (exit %d)", self.fatal_rc)
                    break
                stop.wait(0.05)  # the loop's tick; events and exits are handled each tick
        except Exception:
            log.exception("supervisor: failed")
            self.shutdown()
            return 1
        self.shutdown()
        return self.fatal_rc or 0

    def shutdown(self) -> None:
        log.info("supervisor: stopping")
        for c in self.children.values():
            spare, c.spare = c.spare, None
            drop_spare(spare)
        services = [c for n, c in self.children.items() if n != ROUTER]
        self._stop_group(services)
        if self.node is not None:
            self.node.close()
            self.node = None
        router = self.children.get(ROUTER)
        if router is not None:
            self._stop_group([router])
        for c in self.children.values():
            if c.log_fh is not None:
                c.log_fh.close()
                c.log_fh = None
        self._write_state()
        log.info("supervisor: stopped")

    def _stop_group(self, children: list[Child]) -> None:
        running = [c for c in children if c.running]
        for c in running:
            c.popen.send_signal(signal.SIGINT)  # type: ignore[union-attr]
        for sig, grace in ((signal.SIGTERM, self.graph.stop_grace_s), (signal.SIGKILL, 2.0), (None, 5.0)):
            deadline = time.monotonic() + grace
            for c in running:
                try:
                    c.popen.wait(max(deadline - time.monotonic(), 0.0))  # type: ignore[union-attr]
                except subprocess.TimeoutExpired:
                    pass
            running = [c for c in running if c.running]
            if not running or sig is None:
                break
            for c in running:
                log.warning("supervisor: %s did not stop; sending %s", c.spec.name, sig.name)
                c.popen.send_signal(sig)  # type: ignore[union-attr]
        for c in children:
            if c.popen is not None:
                rc = c.popen.poll()
                c.last_rc = rc
                c.state, c.token = "stopped", False
                log.info("supervisor: %s stopped rc=%s", c.spec.name, rc)


# ----------------------------------------------------------------------------- entry point


@dataclass(frozen=True)
class SupervisorConfig:
    graph: str
    log_dir: str
    only: list[str] | None = None
    overrides: dict[str, str] = field(default_factory=dict)


def main(config: SupervisorConfig, stop: threading.Event | None = None) -> int:
    stop = stop or threading.Event()
    log_dir = Path(config.log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    fmt = logging.Formatter("%(asctime)s %(levelname)s %(message)s")
    for handler in (logging.FileHandler(log_dir / "supervisor.log"), logging.StreamHandler(sys.stderr)):
        handler.setFormatter(fmt)
        log.addHandler(handler)
    log.setLevel(logging.INFO)
    try:
        graph = load_graph(config.graph, log_dir, config.overrides, config.only)
    except GraphError as e:
        log.error("supervisor: %s", e)
        return 2
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    log.info("supervisor: graph %s, %d services, router %s, vars %s", graph.path, len(graph.services),
             graph.endpoint, graph.vars)
    return Supervisor(graph, log_dir).run(stop)


def parse_args(argv: list[str] | None = None) -> SupervisorConfig:
    ap = argparse.ArgumentParser(prog="python -m deploy.supervisor", description="Run the splatpilot process graph.")
    ap.add_argument("graph", help="graph file, e.g. deploy/graph.toml")
    ap.add_argument("--log-dir", required=True, help="one log per service is written here")
    ap.add_argument("--only", default=None, help="comma-separated service names (the router always runs)")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                    help="override a [vars] entry (or robot / prefix); repeatable")
    a = ap.parse_args(argv)
    overrides = {}
    for item in a.sets:
        key, sep, value = item.partition("=")
        if not sep or not key:
            ap.error(f"--set {item!r}: expected KEY=VALUE")
        overrides[key.strip()] = value
    only = [n.strip() for n in a.only.split(",") if n.strip()] if a.only else None
    return SupervisorConfig(graph=a.graph, log_dir=a.log_dir, only=only, overrides=overrides)


if __name__ == "__main__":
    sys.exit(main(parse_args()))
