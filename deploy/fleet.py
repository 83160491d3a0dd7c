"""The fleet graph: N robots on H hosts sharing one site map, over linked Zenoh routers (issue 18).

    python -m deploy.fleet write --robots 8 --hosts 3 --out runs/fleet.toml [--netns sp] [--rate-hz 50]
    python -m deploy.supervisor runs/fleet.toml --log-dir runs/fleet      # run it (deploy/supervisor.py)

`write` generates the graph: a graph file as deploy/graph.toml's (deploy/schema.py's model) with
[fleet] (the site, the robots, their starts and goals), one [[host]] per host and one [[service]]
per process, each with its `host`, `robot` and `role`, instead of a hand-written one. Host h0 is
the site: its router, the site map store (`--site`: map keys `<prefix>/<site>/map/*`, every
robot's observations fused), the site safety service (services.fleet_safety: the map row and the
pair rows of every robot), with `planner=True` the site planner (services.planner `--robots`:
every robot's routes on the site map; each controller then requires it) and the gateway
(`--robots`: /robots/{id}/goals). Every other host runs its own router, linked to h0's (a star),
and the simulator and controller of its robots (round robin over h1..h<H-1>; with H = 1
everything runs on h0). Each service is a Zenoh client of its own host's router.

With `--netns NAME` the hosts are the network namespaces of deploy/netns.sh (NAME-h<i>,
10.231.0.(10+i)); without, every host's router listens on its own loopback port. `load` checks
each service's keys against shared.wire.keys.Keys and its stall rule (STALL_RULES, as
deploy/graph.toml's). The supervisor runs it per host (routers, netns, stall watchdogs,
restarts, partitions: deploy/hosts.py); the bus (routers' config, identities, the generated
ACL): deploy/fleet_bus.py.
"""

from __future__ import annotations

import argparse
import math
import sys
import tomllib
from pathlib import Path
from typing import Any

from deploy.graph import parse_stall
from shared.safety.dynamics import FLEET_MODELS
from shared.wire.keys import Keys

ROUTER_PORT = 7447
SUBNET = "10.231.0"

# SCHED_FIFO priorities of the loop's processes (generate(realtime=True)); as deploy/graph.toml's:
# the simulator (the robot's clock) above the site's safety service above the controllers and routers
LOOP_RT_PRIORITY = {"simulator": 60, "fleet_safety": 55, "controller": 50, "router": 50}


# relative keys (Keys.RELATIVE values) each role uses; checked at load
ROLE_KEYS: dict[str, dict[str, list[str]]] = {
    "map_store": {"pubs": ["map/version"], "subs": ["sim/observation"], "queryables": ["map/query", "map/update"]},
    "fleet_safety": {"pubs": ["safety/terms"], "subs": ["sim/state"], "gets": ["map/query"]},
    "gateway": {"pubs": ["params"], "subs": ["sim/state_slow", "ctrl/goal_status"], "gets": ["ctrl/goal"],
                "queryables": ["params"]},
    "simulator": {"pubs": ["sim/state", "sim/state_slow", "sim/collision", "sim/observation"], "subs": ["ctrl/cmd"],
                  "queryables": ["sim/control"]},
    "controller": {"pubs": ["ctrl/cmd", "ctrl/goal_status", "ctrl/telemetry", "ctrl/telemetry_slow"],
                   # map/*: the site's, the shield's barrier (services.controller.shielding)
                   "subs": ["sim/state", "safety/terms", "sim/collision", "plan/path", "map/version"],
                   "queryables": ["ctrl/goal"], "gets": ["plan/request", "map/query"]},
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



AUTH_MODES = ("acl", "off")  # acl: usrpwd for every session and router link + the generated ACL; off: open bus

# A fleet service that exits while the run is up is restarted at once (0.01 s, then doubling: under
# 0.2 s for the fifth) with the same command and credentials, at most 5 times in a run (max_s: the
# failures never reset within a day), never after EXIT_CONFIG; a service's start may take 180 s.
# SPLATPILOT_MAP_DIR off: no map files on the hosts (the site map store serves the map).
FLEET_DEFAULTS: dict[str, Any] = {"restart": "always", "max_restarts": 5,
                                  "backoff": {"initial_s": 0.01, "max_s": 86400.0},
                                  "env": {"SPLATPILOT_MAP_DIR": "off"}}
ALIVE_TIMEOUT_S = 180.0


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
         "args": ["--connect", "{zenoh_connect}", "--robot", site, "--prefix", prefix, "--site", site,
                  f"--scene={scene}", "--map-dir", "off"] + (["--fuse-observations"] if obs_hz > 0 else [])},
        {"name": "fleet_safety", "host": "h0", "robot": site, "module": "services.fleet_safety",
         "role": "fleet_safety",
         "args": ["--connect", "{zenoh_connect}", "--robots", ",".join(ids), "--site", site, "--prefix", prefix,
                  "--model", model, "--rate-hz", str(rate_hz)]},
        {"name": "gateway", "host": "h0", "robot": site, "module": "services.gateway", "role": "gateway",
         "args": ["--zenoh-connect", "{zenoh_connect}", "--robot", site, "--prefix", prefix, "--robots", ",".join(ids),
                  "--port", str(gateway_port or (8080 if netns else 0)), "--host", "127.0.0.1"]},
    ]
    if planner:  # one planner for the site: every robot's routes on the one map (its grid built once)
        services.insert(2, {"name": "planner", "host": "h0", "robot": site, "module": "services.planner",
                            "role": "planner",
                            "args": ["--connect", "{zenoh_connect}", "--robots", ",".join(ids), "--site", site,
                                     "--prefix", prefix, "--model", model]})
    for i, (rid, start) in enumerate(zip(ids, start_positions(robots), strict=True)):
        host = f"h{host_of(i, hosts)}"
        services.append({"name": f"{rid}.simulator", "host": host, "robot": rid, "module": "services.simulator",
                         "role": "simulator",
                         "args": ["--connect", "{zenoh_connect}", "--robot", rid, "--prefix", prefix, "--model", model,
                                  f"--scene={scene}", "--position=" + ",".join(str(v) for v in start),
                                  "--rate-hz", str(rate_hz), "--obs-hz", str(obs_hz),
                                  "--command-max-age", str(round(command_hold_ticks / rate_hz, 4)),
                                  "--state-file", "{log_dir}/" + f"{rid}.simulator.state"]})
        services.append({"name": f"{rid}.controller", "host": host, "robot": rid, "module": "services.controller",
                         "role": "controller",
                         "args": ["--connect", "{zenoh_connect}", "--robot", rid, "--site", site, "--model", model,
                                  "--planner", "required" if planner else "optional",
                                  "--state-dir", "{log_dir}/" + f"{rid}.controller"]})
    for s in services:
        s.update(ROLE_KEYS[s["role"]])
        s["stall"] = dict(STALL_RULES[s["role"]])
        if realtime and s["role"] in LOOP_RT_PRIORITY:
            s["rt_priority"] = LOOP_RT_PRIORITY[s["role"]]
    return {"graph": {"robot": site, "prefix": prefix, "alive_timeout_s": ALIVE_TIMEOUT_S},
            "zenoh": {"auth": auth}, "vars": {"realtime": "on" if realtime else "off"},
            "defaults": {k: dict(v) if isinstance(v, dict) else v for k, v in FLEET_DEFAULTS.items()},
            "fleet": {"site": site, "robots": ids, "hosts": hosts, "rate_hz": rate_hz,
                      "model": model, "scene": scene, "netns": netns,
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
    lines = ["# A fleet graph, generated by `python -m deploy.fleet write` (do not edit by hand: regenerate);",
             "# run it with `python -m deploy.supervisor FILE --log-dir DIR`.",
             "# Keys (pubs, subs, queryables, gets) are relative to <prefix>/<robot>/ (map/* of the site: "
             "<prefix>/<site>/); checked against shared.wire.keys.Keys at load."]
    for table in ("graph", "zenoh", "vars", "defaults", "fleet"):
        lines += ["", f"[{table}]"] + [f"{k} = {_toml_value(v)}" for k, v in graph[table].items()]
    for table in ("host", "service"):
        for item in graph[table]:
            lines += ["", f"[[{table}]]"] + [f"{k} = {_toml_value(v)}" for k, v in item.items()]
    return "\n".join(lines) + "\n"


def check_graph(graph: dict[str, Any]) -> None:
    """Every service's keys are Keys' relative keys, its host exists, its names are valid chunks,
    its stall rule (if any) is one of deploy/supervisor.py's on its own subs and pubs."""
    hosts = {h["name"] for h in graph["host"]}
    known = set(Keys.RELATIVE.values())
    f = {**graph["fleet"], "prefix": graph["graph"]["prefix"]}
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
    return 2


if __name__ == "__main__":
    sys.exit(main())
