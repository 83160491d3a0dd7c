"""The fleet graph: N robots on H hosts sharing one site map, over linked Zenoh routers (issue 18).

    python -m deploy.fleet write --robots 8 --hosts 3 --out runs/fleet.toml [--netns sp] [--rate-hz 50]
    python -m deploy.fleet run runs/fleet.toml --log-dir runs/fleet [--seconds 60]

`write` generates the graph (a TOML file: [fleet], one [[host]] per host, one [[service]] per
process) instead of a hand-written one. Host h0 is the site: its router, the site map store
(`--site`: map keys `<prefix>/<site>/map/*`, every robot's observations fused), the site
safety service (services.fleet_safety: the map row and the pair rows of every robot), with
`planner=True` the site planner (services.planner `--robots`: every robot's routes on the site
map; each controller then requires it) and the gateway (`--robots`: /robots/{id}/goals). Every
other host runs its own router, linked to h0's (a star), and the simulator and controller of its
robots (round robin over h1..h<H-1>; with H = 1 everything runs on h0). Each service is a Zenoh
client of its own host's router.

With `--netns NAME` the hosts are the network namespaces of deploy/netns.sh (NAME-h<i>,
10.231.0.(10+i)); without, every host's router listens on its own loopback port. `run` (and
`FleetRun`, which the benchmark and the tests use) checks each service's keys against
shared.wire.keys.Keys, starts the routers, then the services (`ip netns exec` for a namespace
host), waits until each has printed "ready", and stops them all (SIGINT, then SIGKILL) at the
end. `cut(host)` / `join(host)` set that host's link down / up (a partition).

A service that exits while the run is up is restarted at once with the same command and
credentials (at most MAX_RESTARTS times; never after exit code 78, a configuration error). A
simulator resumes its last state (`--state-file`), a controller its goal (`--state-dir`), both
under the run's log directory.

Stall rules: every service has a `stall` table (STALL_RULES, as deploy/graph.toml's). One
watchdog per host (deploy/watchdog.py, in that host's namespace, a client of its router as
`<host>.watchdog`) applies them to its host's services from their heartbeats; FleetRun reads
its verdicts and SIGKILLs the process it started ("stalled: <reason>" in the service's log),
and the restart above brings it back.

With auth = "acl" (the default) every session authenticates (usrpwd) as `<robot>.<role>`, and
each router enforces the generated default-deny ACL (`fleet_access_control`; docs/design/fleet.md,
"The bus is authenticated").
"""

from __future__ import annotations

import argparse
import math
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from shared.safety.dynamics import FLEET_MODELS

ROOT = Path(__file__).resolve().parent.parent
NETNS_SH = ROOT / "deploy" / "netns.sh"
ROUTER_PORT = 7447
ROUTER_LEASE_MS = 1500  # between routers: a cut link is closed after this, and redialled every <= 0.5 s

# the routers' config (each host's router): loopback-style defaults of shared.wire.config plus a short
# lease, so that after a partition the link is redialled at once instead of waiting on TCP's backoff
ROUTER_CONFIG = """{
  mode: "router",%s
  scouting: { multicast: { enabled: false } },
  connect: { timeout_ms: { router: -1, peer: -1, client: 10000 },
             retry: { period_init_ms: 50, period_max_ms: 500, period_increase_factor: 2 } },
  transport: { link: { tx: { lease: %d, keep_alive: 4 } } },
}
"""
SUBNET = "10.231.0"


# SCHED_FIFO priorities of the loop's processes (generate(realtime=True)); as deploy/graph.toml's:
# the simulator (the robot's clock) above the site's safety service above the controllers and routers
LOOP_RT_PRIORITY = {"simulator": 60, "fleet_safety": 55, "controller": 50, "router": 50}


def new_zid() -> str:
    """A fresh Zenoh id: 32 lowercase hex digits, no leading 0 (zenoh refuses one)."""
    return f"{secrets.randbits(128) | (1 << 127):032x}"


def router_config(lease_ms: int, zid: str | None = None) -> str:
    """ROUTER_CONFIG with the lease and, when given, the router's Zenoh id (hex): the ACL
    recognises the router a router dialled by its id (usrpwd authenticates the dialling side only)."""
    return ROUTER_CONFIG % (f'\n  id: "{zid}",' if zid else "", lease_ms)

# relative keys (Keys.RELATIVE values) each role uses; checked at load
ROLE_KEYS: dict[str, dict[str, list[str]]] = {
    "map_store": {"pubs": ["map/version"], "subs": ["sim/observation"], "queryables": ["map/query", "map/update"]},
    "fleet_safety": {"pubs": ["safety/terms"], "subs": ["sim/state"], "gets": ["map/query"]},
    "gateway": {"pubs": ["params"], "subs": ["sim/state_slow", "ctrl/goal_status"], "gets": ["ctrl/goal"],
                "queryables": ["params"]},
    "simulator": {"pubs": ["sim/state", "sim/state_slow", "sim/collision", "sim/observation"], "subs": ["ctrl/cmd"],
                  "queryables": ["sim/control"]},
    "controller": {"pubs": ["ctrl/cmd", "ctrl/goal_status", "ctrl/telemetry", "ctrl/telemetry_slow"],
                   "subs": ["sim/state", "safety/terms", "sim/collision", "plan/path"], "queryables": ["ctrl/goal"],
                   "gets": ["plan/request"]},
    "planner": {"pubs": ["plan/path"], "subs": ["sim/state_slow", "map/version", "params"],
                "queryables": ["plan/request"], "gets": ["map/query", "params"]},
}


# The stall rules per role (shared/wire/stall.py; keys relative to the robot, a site service's summed over
# the robots): detection within after_s + one heartbeat for the loop, as deploy/graph.toml's.
STALL_RULES: dict[str, dict[str, Any]] = {
    "simulator": {"output": "sim/state", "after_s": 0.8},  # it publishes every tick
    "controller": {"input": "sim/state", "output": "ctrl/cmd", "after_s": 0.8},  # a command (or a brake) per state
    "fleet_safety": {"input": "sim/state", "output": "safety/terms", "after_s": 0.8},  # terms per state
    "map_store": {"after_s": 10.0},
    "gateway": {"after_s": 10.0},
    "planner": {"after_s": 10.0},  # it answers on demand: only its heartbeat is watched
}


# Bus identities (auth = "acl"): every service authenticates as `<robot>.<role>` (a site service as
# `<site>.<role>`), each host's benchmark monitor as `<host>.monitor` and stall watchdog as
# `<host>.watchdog` (the heartbeats of watchdog_roots), every router as "router".
# The router of each host enforces the generated access control (default deny) on its own clients:
# a robot's services get only their robot's keys (shared.wire.acl.TABLE for their role, rooted at
# <prefix>/<robot>/), the site services the site's keys and, per robot, what they serve.
FLEET_SITE_GRANTS: dict[str, dict[str, list[str]]] = {  # per robot, besides the role's site keys
    "fleet_safety": {"pub": ["safety/terms"], "sub": ["sim/state"]},
    "gateway": {"sub": ["sim/state_slow", "ctrl/goal_status"], "get": ["ctrl/goal"]},
    "map_store": {},
    "planner": {"pub": ["plan/path"], "sub": ["sim/state_slow"], "queryable": ["plan/request"]},
    "monitor": {"sub": ["sim/state", "ctrl/cmd", "sim/collision", "ctrl/goal_status"]},
}
FLEET_SITE_OWN: dict[str, dict[str, Any]] = {  # on the site's own root (map_store, gateway: the table's)
    "fleet_safety": {"sub": ["map/version"], "get": ["map/query"]},
    "planner": {"sub": ["map/version", "params"], "get": ["map/query", "params"]},
    "monitor": {},
}
# router <-> router links: what a router forwards for its clients (already checked at their own router)
ROUTER_LINK_MESSAGES = ["put", "delete", "declare_subscriber", "declare_queryable", "query", "reply",
                        "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"]


def identity(service: dict[str, Any]) -> str:
    """The Zenoh username of a fleet service: `<robot>.<role>` (r3.controller, site.gateway)."""
    return f"{service['robot']}.{service['role']}"


def fleet_access_control(graph: dict[str, Any], router_zids: dict[str, str] | None = None) -> dict[str, Any]:
    """The routers' `access_control` for a fleet graph: default deny; one subject per identity
    (module comment above); the robot services' rules are shared.wire.acl's for their role on
    their own robot's root; the routers' links carry everything under the prefix.

    A router link has two ends. The dialled router (h0) sees the dialling one authenticated as
    user "router" (usrpwd). The dialling router sees the dialled one by its Zenoh id only
    (usrpwd is one-way): `router_zids` ({host: hex id}, set in each router's config) names the
    routers that are dialled (those that some host links to). Without it no dialled router is
    recognised and no traffic crosses a link."""
    from shared.wire.acl import TABLE, _rule, identity_rules
    from shared.wire.keys import Keys

    f = graph["fleet"]
    prefix, site, robots = str(f["prefix"]), str(f["site"]), [str(r) for r in f["robots"]]
    observations = Keys(site, prefix).all_robots("sim/observation")  # the site map store's one pattern
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []

    def add(name: str, mine: list[dict[str, Any]]) -> None:
        rules.extend(mine)
        subjects.append({"id": name, "usernames": [name]})
        policies.append({"rules": [r["id"] for r in mine], "subjects": [name]})

    def on(root: Keys, rels: Any) -> list[str]:
        return [f"{root.root}/{r}" for r in rels]

    entries: list[tuple[str, str, str, str]] = [(identity(s), str(s["robot"]), str(s["role"]), str(s["name"]))
                                               for s in graph["service"]]
    entries += [(f"{h['name']}.monitor", str(h["name"]), "monitor", f"monitor_{h['name']}") for h in graph["host"]]
    for h in graph["host"]:  # a stall watchdog hears the heartbeats of its host's roots, nothing else
        name = f"{h['name']}.watchdog"
        add(name, identity_rules(name, Keys(str(h["name"]), prefix), [], [], [], [], False, token_name="watchdog",
                                 health_of=[Keys(r, prefix) for r in watchdog_roots(graph, str(h["name"]))]))
    for name, robot, role, node_name in entries:
        home = Keys(robot, prefix)
        token = node_name.split(".")[-1]  # the ServiceNode's name: its liveliness token alive/<token>
        if robot != site and role in ("simulator", "controller"):  # a robot's own services
            e = TABLE[role]
            mine = identity_rules(name, home, on(home, e.get("pub", ())), on(home, e.get("sub", ())),
                                  on(home, e.get("queryable", ())), on(home, e.get("get", ())), False,
                                  token_name=token)
            if role == "simulator":  # the site map store subscribes every robot's observations as one pattern
                mine.append(_rule(f"{name}.observation.in", "egress", ["declare_subscriber"], [observations]))
            add(name, mine)
            continue
        own = FLEET_SITE_OWN.get(role, TABLE.get(role, {}))
        grants = FLEET_SITE_GRANTS[role]
        per = {k: [x for r in robots for x in on(Keys(r, prefix), grants.get(k, ()))] for k in ROLES_}
        sub = on(home, own.get("sub", ())) + per["sub"]
        if role == "map_store":
            sub = [k for k in sub if not k.endswith("/sim/observation")] + [observations]
        mine = identity_rules(name, home, on(home, own.get("pub", ())) + per["pub"], sub,
                              on(home, own.get("queryable", ())) + per["queryable"],
                              on(home, own.get("get", ())) + per["get"], bool(own.get("watch")), token_name=token)
        add(name, mine)
    everything = [f"{prefix}/**"]
    link_rules = [_rule("router.in", "ingress", ROUTER_LINK_MESSAGES, everything),
                  _rule("router.out", "egress", ROUTER_LINK_MESSAGES, everything)]
    rules.extend(link_rules)
    subjects.append({"id": "router", "usernames": ["router"]})
    dialled = sorted({str(h["link"]) for h in graph["host"] if h.get("link")})
    zids = [router_zids[h] for h in dialled if router_zids and h in router_zids]
    router_subjects = ["router"]
    if zids:
        subjects.append({"id": "router.dialled", "zids": zids})
        router_subjects.append("router.dialled")
    policies.append({"rules": [r["id"] for r in link_rules], "subjects": router_subjects})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


ROLES_ = ("pub", "sub", "queryable", "get")
AUTH_MODES = ("acl", "off")  # acl: usrpwd for every session and router link + the generated ACL; off: open bus


def write_fleet_auth(graph: dict[str, Any], directory: str | Path,
                     router_zids: dict[str, str] | None = None) -> dict[str, str]:
    """Fresh credentials for every identity of the graph (+ the routers') and the generated
    ACL in `directory` (0700, files 0600: users.txt, credentials.json, acl.json; as
    shared.wire.acl.write_auth_dir). Returns {username: password}."""
    import json

    from shared.wire.acl import _write_private, write_auth_dir

    names = [identity(s) for s in graph["service"]] + [f"{h['name']}.{who}" for h in graph["host"]
                                                       for who in ("monitor", "watchdog")]
    users = write_auth_dir(directory, names, acl=False)
    _write_private(Path(directory) / "acl.json", json.dumps(fleet_access_control(graph, router_zids), indent=1))
    return users


def watchdog_roots(graph: dict[str, Any], host: str) -> list[str]:
    """The roots whose heartbeats the watchdog of `host` hears: those of its services and, where a
    site service runs, every robot's (their states are its inputs)."""
    f = graph["fleet"]
    mine = {str(s["robot"]) for s in graph["service"] if s["host"] == host}
    if str(f["site"]) in mine:
        mine |= {str(r) for r in f["robots"]}
    return sorted(mine)


def robot_ids(n: int) -> list[str]:
    return [f"r{i}" for i in range(n)]


CIRCLE = {"center": (0.2, -0.9), "radius": 1.8, "phase": 0.26}  # stonehenge: inside the ring and the horseshoe


def start_positions(n: int, height: float = 1.0, circle: dict[str, Any] | None = None
                    ) -> list[tuple[float, float, float]]:
    """Robots on a circle; each one's goal is its antipode (`goal_positions`). The default circle
    lies in stonehenge's open middle, clear of the trilithons (h_s >= 0.23 m at every start for 8)."""
    c = circle or CIRCLE
    (cx, cy), r, ph = c["center"], c["radius"], c["phase"]
    angles = [ph + 2 * math.pi * i / n for i in range(n)]
    return [(round(cx + r * math.cos(a), 4), round(cy + r * math.sin(a), 4), height) for a in angles]


def goal_positions(n: int, height: float = 1.0, circle: dict[str, Any] | None = None
                   ) -> list[tuple[float, float, float]]:
    c = circle or CIRCLE
    (cx, cy) = c["center"]
    return [(round(2 * cx - x, 4), round(2 * cy - y, 4), z) for x, y, z in start_positions(n, height, circle)]


def host_of(i: int, hosts: int) -> int:
    return 0 if hosts == 1 else 1 + i % (hosts - 1)


def generate(robots: int, hosts: int, *, netns: str = "", rate_hz: float = 50.0, model: str = "drone",
             scene: str = "stonehenge", prefix: str = "splatpilot", site: str = "site",
             obs_hz: float = 0.0, gateway_port: int = 0, command_hold_ticks: float = 2.5,
             auth: str = "acl", realtime: bool = False, planner: bool = False) -> dict[str, Any]:
    """The fleet graph as a dict (written as TOML by `write`).

    command_hold_ticks: a simulator applies a command for at most this many control periods,
    then brakes by itself (its --command-max-age; the one-robot graph's default is 0.2 s = 10
    ticks at 50 Hz). The rows' 1 cm sampled-data margin covers one period of hold; on the loaded
    machine the controller's up-to-0.1 s wait for late terms made the simulator hold a command
    for 5-6 periods, and the 10-minute run grazed floaters by up to 2.8 mm (docs/experiments/fleet/README.md).

    planner: the site planner on h0, required by every controller (routes round the stones); False
    (the default: on 2 cores it measured worse, docs/experiments/fleet/README.md): no planner, each controller flies
    straight at its goal (the nominal controller)."""
    if not 1 <= robots <= 64 or not 1 <= hosts <= 16:
        raise ValueError(f"robots 1..64 and hosts 1..16, got {robots}, {hosts}")
    if auth not in AUTH_MODES:
        raise ValueError(f"auth: expected one of {', '.join(AUTH_MODES)}, got {auth!r}")
    ids = robot_ids(robots)
    host_list = []
    for h in range(hosts):
        host_list.append({"name": f"h{h}", "netns": f"{netns}-h{h}" if netns else "",
                          "address": f"{SUBNET}.{10 + h}" if netns else "127.0.0.1",
                          "port": ROUTER_PORT if netns else 0, "link": "" if h == 0 else "h0"})
    services: list[dict[str, Any]] = [
        {"name": "map_store", "host": "h0", "robot": site, "module": "services.map_store", "role": "map_store",
         "args": ["--connect", "{connect}", "--robot", site, "--prefix", prefix, "--site", site,
                  f"--scene={scene}", "--map-dir", "off"] + (["--fuse-observations"] if obs_hz > 0 else [])},
        {"name": "fleet_safety", "host": "h0", "robot": site, "module": "services.fleet_safety",
         "role": "fleet_safety",
         "args": ["--connect", "{connect}", "--robots", ",".join(ids), "--site", site, "--prefix", prefix,
                  "--model", model, "--rate-hz", str(rate_hz)]},
        {"name": "gateway", "host": "h0", "robot": site, "module": "services.gateway", "role": "gateway",
         "args": ["--zenoh-connect", "{connect}", "--robot", site, "--prefix", prefix, "--robots", ",".join(ids),
                  "--port", str(gateway_port or (8080 if netns else 0)), "--host", "127.0.0.1"]},
    ]
    if planner:  # one planner for the site: every robot's routes on the one map (its grid built once)
        services.insert(2, {"name": "planner", "host": "h0", "robot": site, "module": "services.planner",
                            "role": "planner",
                            "args": ["--connect", "{connect}", "--robots", ",".join(ids), "--site", site,
                                     "--prefix", prefix, "--model", model]})
    for i, (rid, start) in enumerate(zip(ids, start_positions(robots), strict=True)):
        host = f"h{host_of(i, hosts)}"
        services.append({"name": f"{rid}.simulator", "host": host, "robot": rid, "module": "services.simulator",
                         "role": "simulator",
                         "args": ["--connect", "{connect}", "--robot", rid, "--prefix", prefix, "--model", model,
                                  f"--scene={scene}", "--position=" + ",".join(str(v) for v in start),
                                  "--rate-hz", str(rate_hz), "--obs-hz", str(obs_hz),
                                  "--command-max-age", str(round(command_hold_ticks / rate_hz, 4)),
                                  "--state-file", "{log_dir}/" + f"{rid}.simulator.state"]})
        services.append({"name": f"{rid}.controller", "host": host, "robot": rid, "module": "services.controller",
                         "role": "controller",
                         "args": ["--connect", "{connect}", "--robot", rid, "--model", model,
                                  "--planner", "required" if planner else "optional",
                                  "--state-dir", "{log_dir}/" + f"{rid}.controller"]})
    for s in services:
        s.update(ROLE_KEYS[s["role"]])
        s["stall"] = dict(STALL_RULES[s["role"]])
        if realtime and s["role"] in LOOP_RT_PRIORITY:
            s["rt_priority"] = LOOP_RT_PRIORITY[s["role"]]
    return {"fleet": {"prefix": prefix, "site": site, "robots": ids, "hosts": hosts, "rate_hz": rate_hz,
                      "model": model, "scene": scene, "netns": netns, "auth": auth,
                      "router_rt_priority": LOOP_RT_PRIORITY["router"] if realtime else 0,
                      "starts": [list(p) for p in start_positions(robots)],
                      "goals": [list(p) for p in goal_positions(robots)]},
            "host": host_list, "service": services}


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):  # an inline table (a service's stall rule)
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {type(v).__name__} as TOML")


def to_toml(graph: dict[str, Any]) -> str:
    lines = ["# A fleet graph, generated by `python -m deploy.fleet write` (do not edit by hand: regenerate).",
             "# Keys (pubs, subs, queryables, gets) are relative to <prefix>/<robot>/ (map/* of the site: "
             "<prefix>/<site>/); checked against shared.wire.keys.Keys at load.", "", "[fleet]"]
    lines += [f"{k} = {_toml_value(v)}" for k, v in graph["fleet"].items()]
    for table in ("host", "service"):
        for item in graph[table]:
            lines += ["", f"[[{table}]]"] + [f"{k} = {_toml_value(v)}" for k, v in item.items()]
    return "\n".join(lines) + "\n"


def check_graph(graph: dict[str, Any]) -> None:
    """Every service's keys are Keys' relative keys, its host exists, its names are valid chunks,
    its stall rule (if any) is one of deploy/supervisor.py's on its own subs and pubs."""
    from deploy.supervisor import parse_stall
    from shared.wire.keys import Keys

    hosts = {h["name"] for h in graph["host"]}
    known = set(Keys.RELATIVE.values())
    f = graph["fleet"]
    for s in graph["service"]:
        where = f"service {s.get('name')!r}"
        if s.get("host") not in hosts:
            raise ValueError(f"{where}: unknown host {s.get('host')!r}")
        Keys(str(s["robot"]), str(f["prefix"]), str(f["site"]))  # valid chunks
        for kind in ("pubs", "subs", "queryables", "gets"):
            for rel in s.get(kind, []):
                if rel not in known:
                    raise ValueError(f"{where}: {kind} {rel!r} is not a key of shared.wire.keys.Keys")
        parse_stall(s, {k: list(s.get(k, [])) for k in ("pubs", "subs")}, where)  # GraphError: a ValueError


def load(path: str | Path) -> dict[str, Any]:
    with open(path, "rb") as fh:
        graph = tomllib.load(fh)
    check_graph(graph)
    return graph


def netns_check() -> str | None:
    """None when deploy/netns.sh can create namespaces here, else why not."""
    if sys.platform != "linux":
        return f"network namespaces need Linux (this is {sys.platform})"
    try:
        r = subprocess.run(["bash", str(NETNS_SH), "check"], capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired) as e:
        return f"deploy/netns.sh check failed: {e}"
    return None if r.returncode == 0 else (r.stdout.strip() or r.stderr.strip() or "netns.sh check failed")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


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
CONFIG_ERROR_RC = 78  # a service's "configuration error" exit (services.common.ConfigError): never restarted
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
        import json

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
        exited with CONFIG_ERROR_RC. The controllers and the site safety service restart with
        nothing to resume: a robot brakes while its loop is down (no terms, or no commands: the
        simulator's own brake)."""
        while not self._stopping.wait(period_s):  # polling child exits: Popen offers no wait on several
            for p in services:
                with self._lock:
                    rc = p.popen.poll()
                    if rc is None or self._stopping.is_set() or rc == CONFIG_ERROR_RC or p.restarts >= MAX_RESTARTS:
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
            port = int(h["port"]) or _free_port()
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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m deploy.fleet", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    w = sub.add_parser("write", help="generate a fleet graph TOML")
    w.add_argument("--robots", type=int, required=True)
    w.add_argument("--hosts", type=int, default=1)
    w.add_argument("--netns", default="", help="namespace name of deploy/netns.sh ('': loopback)")
    w.add_argument("--rate-hz", type=float, default=50.0)
    w.add_argument("--model", default="drone", choices=FLEET_MODELS)
    w.add_argument("--scene", default="stonehenge")
    w.add_argument("--obs-hz", type=float, default=0.0, help="observations per robot per second, fused by the site")
    w.add_argument("--auth", default="acl", choices=list(AUTH_MODES),
                   help="acl: per-service credentials + the generated access control (default); off: an open bus")
    w.add_argument("--out", required=True)
    r = sub.add_parser("run", help="run a fleet graph until SIGINT (or --seconds)")
    r.add_argument("graph")
    r.add_argument("--log-dir", required=True)
    r.add_argument("--seconds", type=float, default=None)
    a = ap.parse_args(argv)
    if a.cmd == "write":
        try:
            g = generate(a.robots, a.hosts, netns=a.netns, rate_hz=a.rate_hz, model=a.model, scene=a.scene,
                         obs_hz=a.obs_hz, auth=a.auth)
        except ValueError as e:
            ap.error(str(e))
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(to_toml(g))
        print(f"wrote {a.out}: {a.robots} robots on {a.hosts} hosts")
        return 0
    run = FleetRun(load(a.graph), Path(a.log_dir))
    stop = {"flag": False}
    signal.signal(signal.SIGINT, lambda *_: stop.update(flag=True))
    signal.signal(signal.SIGTERM, lambda *_: stop.update(flag=True))
    with run:
        print(f"fleet: up, gateway {run.gateway_url()}, routers {run.endpoints}", flush=True)
        t_end = math.inf if a.seconds is None else time.monotonic() + a.seconds
        while not stop["flag"] and time.monotonic() < t_end:
            time.sleep(0.5)
    return 0


if __name__ == "__main__":
    sys.exit(main())
