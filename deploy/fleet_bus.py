"""The fleet's bus: the routers' config, the bus identities and the generated access control.

Each host runs its own Zenoh router (h0's the site's, the others linked to it, a star) with
ROUTER_CONFIG: a short lease (ROUTER_LEASE_MS), so that after a partition the link is redialled
at once. With auth = "acl" every session authenticates (usrpwd) as `<robot>.<role>` (`identity`),
and each router enforces `fleet_access_control`, default deny; `write_fleet_auth` writes the
run's credentials and that ACL (docs/design/fleet.md, "The bus is authenticated"). `watchdog_roots`:
the roots whose heartbeats a host's stall watchdog hears (its grants, and its rules file).
"""

from __future__ import annotations

import json
import secrets
from pathlib import Path
from typing import Any

from shared.wire.acl import TABLE, _rule, _write_private, identity_rules, write_auth_dir
from shared.wire.keys import Keys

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


def new_zid() -> str:
    """A fresh Zenoh id: 32 lowercase hex digits, no leading 0 (zenoh refuses one)."""
    return f"{secrets.randbits(128) | (1 << 127):032x}"


def router_config(lease_ms: int, zid: str | None = None) -> str:
    """ROUTER_CONFIG with the lease and, when given, the router's Zenoh id (hex): the ACL
    recognises the router a router dialled by its id (usrpwd authenticates the dialling side only)."""
    return ROUTER_CONFIG % (f'\n  id: "{zid}",' if zid else "", lease_ms)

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
    f = graph["fleet"]
    prefix, site, robots = str(graph["graph"]["prefix"]), str(f["site"]), [str(r) for r in f["robots"]]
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

    site_rels = {Keys.RELATIVE[a] for a in Keys.SITE_KEYS}
    site_root = Keys(site, prefix)

    def on_robot(root: Keys, rels: Any) -> list[str]:  # a robot's service: map/* is the site's (its shield map)
        return [f"{(site_root if r in site_rels else root).root}/{r}" for r in rels]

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
            mine = identity_rules(name, home, on_robot(home, e.get("pub", ())), on_robot(home, e.get("sub", ())),
                                  on_robot(home, e.get("queryable", ())), on_robot(home, e.get("get", ())), False,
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


def write_fleet_auth(graph: dict[str, Any], directory: str | Path,
                     router_zids: dict[str, str] | None = None) -> dict[str, str]:
    """Fresh credentials for every identity of the graph (+ the routers') and the generated
    ACL in `directory` (0700, files 0600: users.txt, credentials.json, acl.json; as
    shared.wire.acl.write_auth_dir). Returns {username: password}."""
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

