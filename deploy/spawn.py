"""How the supervisor starts one service's process: its environment, niceness, real-time
priority and warm spare.

- `service_env`: the environment of a service (its robot, prefix and log dir, its router or its
  peers, its own bus identity only, the graph entry's env).
- `set_nice` and `Scheduler.realtime`: CPU niceness and SCHED_FIFO of a started process;
  `realtime_allowed`: whether this process may give SCHED_FIFO at all.
- `start_spare`, `take_spare`, `drop_spare`: a warm spare (deploy/spare.py): a process that has
  done its imports and waits for "go" on its stdin, to take over the service's next restart.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import threading
from pathlib import Path
from typing import BinaryIO

from deploy.credentials import peer_acl_file
from deploy.records import PEERS_FILE, ROOT, ROUTER, Graph, ServiceSpec

log = logging.getLogger("splatpilot.supervisor")


def service_env(graph: Graph, spec: ServiceSpec, log_dir: Path, credentials: dict[str, str]) -> dict[str, str]:
    """The environment a service starts with: the supervisor's own, less any bus identity, plus
    the graph's (or its own) robot, prefix and log dir, its router (or, for a peer, its listener and
    the other peers; a fleet service: its host's router), its own credentials and its graph entry's env."""
    env = dict(os.environ)
    env.update(PYTHONUNBUFFERED="1", SPLATPILOT_ROBOT=spec.robot or graph.robot, SPLATPILOT_PREFIX=graph.prefix,
               SPLATPILOT_LOG_DIR=str(log_dir.resolve()), SPLATPILOT_SERVICE=spec.name)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    if graph.hosts:  # a fleet graph: its own host's router (a router: the one it dials, if any)
        env.pop("SPLATPILOT_ZENOH_CONNECT", None)
        if spec.connect:
            env["SPLATPILOT_ZENOH_CONNECT"] = spec.connect
    elif spec.name != ROUTER:
        env["SPLATPILOT_ZENOH_CONNECT"] = graph.endpoint
    for k in ("SPLATPILOT_ZENOH_USER", "SPLATPILOT_ZENOH_PASSWORD", "SPLATPILOT_ZENOH_CREDENTIALS"):
        env.pop(k, None)  # each service gets its own identity, never the caller's or a file of all
    user = spec.user or spec.name  # a fleet service's: <robot>.<role>
    if spec.name != ROUTER and user in credentials:
        env["SPLATPILOT_ZENOH_USER"] = user
        env["SPLATPILOT_ZENOH_PASSWORD"] = credentials[user]
    env.pop("SPLATPILOT_ZENOH_PEER_DICTIONARY", None)
    if spec.name in graph.peers:  # a peer of the loop: its own loopback port, linked to the others
        # each peer dials the router and every other peer itself (gossip alone left some pairs
        # unlinked when they started together: tests/deploy/test_peers.py); the ports stay the
        # same across restarts
        env["SPLATPILOT_ZENOH_MODE"] = "peer"
        env["SPLATPILOT_ZENOH_LISTEN"] = graph.peer_endpoints[spec.name] or "none"
        others = [n for n in graph.peers if n != spec.name]
        if graph.auth == "acl":  # under the ACL: only the peers after it (shared.wire.acl.peer_access_control)
            others = list(graph.peers[graph.peers.index(spec.name) + 1:])
            acl = peer_acl_file(graph, spec.name)
            if acl.exists():
                env["SPLATPILOT_ZENOH_PEER_ACL"] = str(acl)
            unixsock = graph.peer_endpoints[spec.name].partition("unixsock-stream/")[2]
            for stale in (Path(unixsock), Path(unixsock + ".lock")) if unixsock else ():
                stale.unlink(missing_ok=True)  # a killed peer's socket: its restart listens there again
        env["SPLATPILOT_ZENOH_CONNECT"] = ",".join([graph.endpoint, *(graph.peer_endpoints[n] for n in others)])
        if graph.auth_dir is not None:
            env["SPLATPILOT_ZENOH_PEER_DICTIONARY"] = str(graph.auth_dir / PEERS_FILE)
    env.update(spec.env)
    return env


def set_nice(popen: subprocess.Popen, spec: ServiceSpec) -> None:
    if spec.nice:
        try:  # its main thread, before it starts any other: they inherit it
            os.setpriority(os.PRIO_PROCESS, popen.pid, min(os.getpriority(os.PRIO_PROCESS, 0) + spec.nice, 19))
        except OSError as e:
            log.warning("supervisor: could not set nice %d on %s: %s", spec.nice, spec.name, e)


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


class Scheduler:
    """SCHED_FIFO for the loop's processes; asked of the OS until it refuses once."""

    def __init__(self) -> None:
        self.refused = False  # the OS refused SCHED_FIFO once: do not ask again

    def realtime(self, pid: int, spec: ServiceSpec) -> None:
        """SCHED_FIFO at spec.rt_priority for every thread of pid; the threads it starts later
        inherit it. Refused (no root, CAP_SYS_NICE or rtprio limit): one warning, normal priority."""
        if not spec.rt_priority or self.refused or not hasattr(os, "sched_setscheduler"):
            return
        try:
            tids = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
        except OSError:
            tids = [pid]
        try:
            for tid in tids:
                try:
                    os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(spec.rt_priority))
                except ProcessLookupError:
                    pass  # a thread (or the process) that ended meanwhile
        except PermissionError as e:
            self.refused = True
            log.warning("supervisor: real-time scheduling refused (%s): the loop runs at normal priority "
                        "(needs root, CAP_SYS_NICE or `ulimit -r`; or --set realtime=off; docs/design/loop.md)", e)


def take_spare(spare: subprocess.Popen | None, spec: ServiceSpec, sched: Scheduler) -> subprocess.Popen | None:
    """The warm spare, told to go, or None (none, or it died)."""
    if spare is None or spare.poll() is not None or spare.stdin is None:
        return None
    sched.realtime(spare.pid, spec)  # before "go": the threads of its session inherit it
    try:
        spare.stdin.write(b"go\n")
        spare.stdin.close()
    except OSError:
        spare.kill()
        return None
    return spare


def start_spare(spec: ServiceSpec, env: dict[str, str], log_fh: BinaryIO | None) -> subprocess.Popen | None:
    """A fresh spare for the next restart (same command and environment; it imports, then waits)."""
    cmd = [sys.executable, "-m", "deploy.spare", *spec.command[2:]]  # command = [python, -m, module, *args]
    try:
        spare = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log_fh, stderr=subprocess.STDOUT,
                                 stdin=subprocess.PIPE, start_new_session=True)
    except OSError as e:
        log.warning("supervisor: no warm spare for %s: %s", spec.name, e)
        return None
    set_nice(spare, spec)
    return spare


def drop_spare(spare: subprocess.Popen | None) -> None:
    """Stop a spare that is no longer wanted (EOF on its stdin; SIGKILL if it lingers)."""
    if spare is None:
        return
    try:
        if spare.stdin is not None:
            spare.stdin.close()  # EOF: it exits without opening a session
    except OSError:
        pass
    try:
        spare.wait(5.0)
    except subprocess.TimeoutExpired:
        spare.kill()
        spare.wait(5.0)
