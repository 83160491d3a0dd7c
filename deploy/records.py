"""The records the supervisor runs from, as deploy/graph.py's loader makes them from a graph file.

`Graph` (one run's graph: its robot, prefix, router endpoint, vars, auth, peers, hosts and its
`ServiceSpec`s, each a resolved command with its policies), `HostSpec` (a fleet graph's host:
its namespace and its router's endpoint), `Backoff` (the restart delays), `GraphError`, and the
names they share with the supervisor (ROUTER, AUTH_DIR, PEERS_FILE, ROUTER_RT_PRIORITY).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from shared.wire.stall import StallRule

ROOT = Path(__file__).resolve().parents[1]
ROUTER = "router"


class GraphError(ValueError):
    """The graph file is invalid; the message names the file, the service and the field."""


@dataclass(frozen=True)
class Backoff:
    initial_s: float = 0.5
    max_s: float = 10.0

    def delay(self, failures: int) -> float:
        return min(self.initial_s * 2.0 ** max(failures - 1, 0), self.max_s)

    def restart_delay(self, failures: int, was_alive_for: float) -> float:
        """Wait before restart number `failures` in a row: none for the first restart of a
        service that had stayed alive for max_s (a one-off fault; the control loop brakes until
        it is back), else `delay` (a crash loop still backs off)."""
        if failures <= 1 and was_alive_for >= self.max_s:
            return 0.0
        return self.delay(failures)


@dataclass(frozen=True)
class ServiceSpec:
    name: str
    command: list[str]  # resolved: [python, -m, module, *args] or the given command + args
    env: dict[str, str]
    keys: dict[str, list[str]]  # {"pubs": [...], "subs": [...], "queryables": [...], "gets": [...]}
    restart: str = "always"
    max_restarts: int = 5
    backoff: Backoff = Backoff()
    alive_timeout_s: float = 30.0
    doc: str = ""
    stall: StallRule | None = None
    nice: int = 0  # CPU niceness (0-19) of its process: services off the control loop yield the CPU to it
    rt_priority: int = 0  # SCHED_FIFO priority (1-99) of its threads; 0: the normal scheduler
    spare: bool = False  # keep a warm spare (deploy/spare.py: imports done) to restart it from
    # a fleet graph's (host mode): where and as whom it runs, and how its start is seen
    host: str | None = None  # its [[host]]
    robot: str | None = None  # its bus root (None: the graph's robot)
    user: str | None = None  # its bus identity (None: its name)
    connect: str | None = None  # its router (a router: the one it dials); None: the graph's endpoint
    netns: str = ""  # run as `ip netns exec <netns> <command>`
    ready: str | None = None  # started once its log shows this line (None: its liveliness token)
    stage: int = 1  # host mode: started once every process of a lower stage is (0 routers, 2 watchdogs)


@dataclass(frozen=True)
class HostSpec:
    name: str
    netns: str
    endpoint: str  # its router's, tcp/<address>:<port>
    link: str  # the host whose router its router dials ("" : none)


@dataclass(frozen=True)
class Graph:
    path: Path
    robot: str
    prefix: str
    endpoint: str  # what services connect to
    router_listen: str | None  # None: an external router
    router_config: str | None
    vars: dict[str, str]
    services: list[ServiceSpec]
    alive_timeout_s: float = 30.0
    stop_grace_s: float = 5.0
    lost_kill_s: float = 15.0
    auth: str = "acl"  # acl | usrpwd | off (only with the supervisor's own router)
    auth_dir: Path | None = None  # <log_dir>/zenoh-auth: users.txt, credentials.json, acl.json, operator.json
    peers: tuple[str, ...] = ()  # Zenoh peers linked directly (auth: they check peers.txt, only each other)
    peer_endpoints: dict[str, str] = field(default_factory=dict)  # peer -> its loopback listener
    hosts: tuple[HostSpec, ...] = ()  # a fleet graph: one router (and watchdog) per host
    fleet: dict[str, Any] = field(default_factory=dict)  # its [fleet] table
    data: dict[str, Any] = field(default_factory=dict)  # the file as read (deploy/fleet_bus.py's input)


AUTH_MODES = ("acl", "usrpwd", "off")
REALTIME_MODES = ("on", "off")  # the var `realtime`: "on" applies the services' rt_priority
# The router carries every loop message: above the loop's services (50), below the robot itself
# (the simulator, 60: it is the one that brakes on stale commands).
ROUTER_RT_PRIORITY = 55
AUTH_DIR = "zenoh-auth"
PEERS_FILE = "peers.txt"
