"""Who may do what on the bus: ONE key table as data, and what is generated from it.

`TABLE` names, for every identity (a service's Zenoh username, which is its service name),
the keys (relative to `<prefix>/<robot>/`, as in `Keys.RELATIVE`) it may

    pub        put (and delete) on
    sub        subscribe to
    queryable  declare a queryable on and reply on
    get        query

Every identity may also declare its own liveliness token `alive/<name>` and publish its
heartbeat `health/<name>` (ServiceNode); those with `watch` may follow `alive/*` (liveliness
subscriber and get) and subscribe to `health/*` (the supervisor's stall detection, the
gateway's health panel).

From the table:

- `access_control(keys, table)`: the router's Zenoh `access_control` config, default deny.
  Each allowed action is split into the message the session sends (ingress at the router)
  and the one the router delivers to it (egress): a publisher's put is ingress-allowed only
  for the key's owner, and delivered only to its subscribers; a query goes only from an
  allowed getter to an allowed queryable, and the reply back the same way.
- `write_auth_dir(dir, names)`: fresh random passwords for a run: `users.txt` (the router's
  usrpwd dictionary), `credentials.json` ({"users": {name: password}, "default": null}),
  `acl.json` (the generated access_control); the directory 0700, every file 0600.

The router (`python -m services.router --auth-dir DIR`) reads the three files; each service
gets only its own user and password (SPLATPILOT_ZENOH_USER / SPLATPILOT_ZENOH_PASSWORD, set
by the supervisor), which `shared.wire.config.zenoh_config` adds to its session config.
See docs/reference/security.md.
"""

from __future__ import annotations

import json
import os
import secrets
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from shared.wire.keys import Keys

ROLES = ("pub", "sub", "queryable", "get")
ROS_ROLES = ROLES + ("token", "watch")  # of an entry's "ros" table: absolute key expressions


def _dds(*types: str) -> list[str]:
    """rmw_zenoh's data keys of message types on any topic and domain (<domain>/<name>/<type>/<hash>):
    a chunk with '::dds_::' never occurs in splatpilot's own keys, so these grant nothing there."""
    return [f"**/{pkg}::msg::dds_::{name}_/*" for pkg, name in (t.split("/") for t in types)]


def _adv(*types: str) -> list[str]:
    """A Zenoh advanced publisher's cache and detection keys under those data keys (transient local:
    <key>/@adv/pub/<zid>/...; a late subscriber queries <key>/@adv/**, the reply carries <key>)."""
    return [k + "/@adv/**" for k in _dds(*types)]


# rmw_zenoh native mode (services.ros_zenoh): what its ROS session puts, takes and declares, and what a
# ROS 2 session logging in to splatpilot's router (identity "ros2": rmw_zenohd, or a node) may do with them.
_ROS_OUT = ("nav_msgs/Odometry", "nav_msgs/Path", "diagnostic_msgs/DiagnosticArray", "sensor_msgs/PointCloud2",
            "visualization_msgs/MarkerArray", "tf2_msgs/TFMessage", "std_msgs/String")
_ROS_IN = ("geometry_msgs/PoseStamped", "std_msgs/Empty")
_ROS_LATCHED = ("nav_msgs/Path", "sensor_msgs/PointCloud2", "std_msgs/String")
ROS_GRAPH = "@ros2_lv/**"  # rmw_zenoh's liveliness tokens (a hermetic namespace: no '**' reaches it)

# The key table. A key that is not listed for an identity is denied to it.
TABLE: dict[str, dict[str, Any]] = {
    "simulator": {
        "pub": ["sim/state", "sim/state_slow", "sim/collision", "sim/observation"],
        "sub": ["ctrl/cmd"],
        "queryable": ["sim/control", "sim/status"],
    },
    "controller": {
        "pub": ["ctrl/cmd", "ctrl/goal_status", "ctrl/telemetry", "ctrl/telemetry_slow"],
        "sub": ["sim/state", "safety/terms", "eig/directions", "params", "sim/collision", "plan/path", "map/version"],
        "queryable": ["ctrl/goal"],
        "get": ["params", "plan/request", "map/query"],  # map: the shield's barrier (services.controller.shielding)
    },
    "safety": {
        "pub": ["safety/terms"],
        "sub": ["sim/state", "params", "map/version"],
        "queryable": ["safety/risk"],
        "get": ["params", "map/query"],
    },
    "map_store": {
        "pub": ["map/version"],
        "sub": ["sim/observation"],
        "queryable": ["map/query", "map/update"],
    },
    "eig": {
        "pub": ["eig/directions"],
        "sub": ["sim/state", "ctrl/goal_status", "params", "map/version"],
        "queryable": ["eig/predict"],  # the Fisher of a candidate view (the looking planner's look decision)
        "get": ["params", "map/query", "safety/risk"],
    },
    "recorder": {
        "sub": ["sim/state", "ctrl/telemetry", "ctrl/goal_status", "map/version", "eig/directions",
                "sim/collision", "plan/path"],
        "queryable": ["recorder/status"],
        "get": ["map/query"],
    },
    "gateway": {
        "pub": ["params"],
        "sub": ["ctrl/goal_status", "ctrl/telemetry_slow", "sim/state_slow", "map/version", "eig/directions",
                "plan/path"],
        "queryable": ["params"],
        "get": ["ctrl/goal", "sim/control", "map/query", "recorder/status", "plan/request"],
        "watch": True,
    },
    "planner": {
        "pub": ["plan/path"],
        "sub": ["sim/state_slow", "params", "map/version"],
        "queryable": ["plan/request"],
        "get": ["params", "map/query", "safety/risk", "eig/predict"],  # eig/predict: look-then-pass
    },
    # safety and controller in one process (services.fused, graph loop = "fused"): what both may do
    "fused": {
        "pub": ["safety/terms", "ctrl/cmd", "ctrl/goal_status", "ctrl/telemetry", "ctrl/telemetry_slow"],
        "sub": ["sim/state", "params", "map/version", "eig/directions", "sim/collision", "plan/path"],
        "queryable": ["safety/risk", "ctrl/goal"],
        "get": ["params", "map/query", "plan/request"],
    },
    # rmw_zenoh native mode (services.ros_zenoh, graph var ros_zenoh = "on"): the bridge's view of the robot
    # on the wire; under "ros" the rmw_zenoh keys its ROS session uses when that is splatpilot's router.
    "ros_zenoh": {
        "sub": ["sim/state_slow", "ctrl/telemetry_slow", "ctrl/goal_status", "plan/path", "map/version"],
        "get": ["ctrl/goal", "map/query"],
        "watch": True,
        "ros": {"pub": _dds(*_ROS_OUT), "sub": _dds(*_ROS_IN), "queryable": _adv(*_ROS_LATCHED) + _dds(*_ROS_LATCHED),
                "token": [ROS_GRAPH] + _adv(*_ROS_LATCHED)},
    },
    # A ROS 2 session on splatpilot's router (rmw_zenohd linked to it, or a node with these credentials):
    # it sees the ROS topics and sends goals; it has no key of the wire.
    "ros2": {
        "ros": {"pub": _dds(*_ROS_IN), "sub": _dds(*_ROS_OUT), "get": _adv(*_ROS_LATCHED) + _dds(*_ROS_LATCHED),
                "token": [ROS_GRAPH] + _adv(*_ROS_OUT, *_ROS_IN), "watch": [ROS_GRAPH] + _adv(*_ROS_LATCHED)},
    },
    "supervisor": {"watch": True},
    # The Foxglove live view (services.foxglove, graph var foxglove = "on"): read-only, it never steers.
    "foxglove": {
        "sub": ["sim/state_slow", "ctrl/telemetry_slow", "plan/path", "map/version"],
        "get": ["map/query"],
    },
    # The ROS 2 bridge (services.ros_bridge, graph var ros = "on" | "external"): it shows ROS what the
    # robot does and hands ROS goals to the controller (as the gateway does); it never commands the robot.
    "ros_bridge": {
        "sub": ["sim/state_slow", "ctrl/telemetry_slow", "ctrl/goal_status", "plan/path", "map/version"],
        "get": ["ctrl/goal", "map/query"],
        "watch": True,
    },
    # External-robot mode (ros = "external"): a ROS 2 robot's odometry in the simulator's place.
    "ros_robot": {
        "pub": ["sim/state", "sim/state_slow"],
        "sub": ["ctrl/cmd"],
    },
    # Read-only tools (splatpilot demo, operator views, tests): they see, they never steer.
    "operator": {
        "sub": ["sim/state", "sim/state_slow", "sim/collision", "sim/observation", "safety/terms", "ctrl/cmd",
                "ctrl/telemetry", "ctrl/telemetry_slow", "ctrl/goal_status", "params", "map/version",
                "eig/directions", "plan/path"],
        "get": ["params", "map/query", "recorder/status", "sim/status"],
        "watch": True,
    },
}

# An identity that stands in for others in a graph variant (never beside them in one run):
# each key still has one owner among the services of a run (tests/wire/test_acl.py).
REPLACES: dict[str, tuple[str, ...]] = {"fused": ("safety", "controller"), "ros_robot": ("simulator",)}

ROUTER_USER = "router"


def known_keys() -> set[str]:
    """Relative keys the table may name: Keys.RELATIVE's values (without the alive and health patterns,
    which every identity has for its own name and `watch` gives for all)."""
    return {rel for rel in Keys.RELATIVE.values() if not rel.endswith("/*")}


def check_table(table: Mapping[str, Mapping[str, Any]]) -> None:
    """Raise ValueError for an unknown role, key or identity name."""
    known = known_keys()
    for name, entry in table.items():
        Keys().alive(name)  # a valid single chunk
        if name == ROUTER_USER:
            raise ValueError(f"acl: {ROUTER_USER!r} is the router's own user")
        for field_name, value in entry.items():
            if field_name == "watch":
                if not isinstance(value, bool):
                    raise ValueError(f"acl: {name}.watch must be a bool")
                continue
            if field_name == "ros":
                _check_ros(name, value)
                continue
            if field_name not in ROLES:
                raise ValueError(f"acl: {name}: unknown role {field_name!r} (roles: {', '.join(ROLES)})")
            for rel in value:
                if rel not in known:
                    raise ValueError(f"acl: {name} {field_name} {rel!r} is not a key of shared.wire.keys.Keys")


def _check_ros(name: str, ros: Mapping[str, Any]) -> None:
    """An entry's "ros" table: roles of ROS_ROLES, each a list of key expressions in rmw_zenoh's
    space only (its liveliness tokens, or keys with a DDS type chunk), never splatpilot's."""
    for role, exprs in ros.items():
        if role not in ROS_ROLES:
            raise ValueError(f"acl: {name}.ros: unknown role {role!r} (roles: {', '.join(ROS_ROLES)})")
        for e in exprs:
            if not (e.startswith("@ros2_lv/") or "::dds_::" in e):
                raise ValueError(f"acl: {name}.ros {role} {e!r} is not an rmw_zenoh key expression")


def ros_rules(name: str, ros: Mapping[str, list[str]]) -> list[dict[str, Any]]:
    """The allow rules (ids `<name>.ros.<what>`) of an identity's "ros" table, both ways as identity_rules'."""
    mine: list[dict[str, Any]] = []
    flows = {"pub": (["put", "delete"], ["declare_subscriber"]), "sub": (["declare_subscriber"], ["put", "delete"]),
             "queryable": (["declare_queryable", "reply"], ["query"]),
             "get": (["query"], ["declare_queryable", "reply"]),
             "token": (["liveliness_token"], []),
             "watch": (["declare_liveliness_subscriber", "liveliness_query"], ["liveliness_token"])}
    for role, (ingress, egress) in flows.items():
        exprs = ros.get(role) or []
        if exprs:
            mine.append(_rule(f"{name}.ros.{role}", "ingress", ingress, exprs))
            if egress:
                mine.append(_rule(f"{name}.ros.{role}.in", "egress", egress, exprs))
    return mine


def owners(role: str, rel: str, table: Mapping[str, Mapping[str, Any]] | None = None) -> list[str]:
    """The identities that have `rel` under `role` (e.g. owners("pub", "sim/state") == ["simulator"])."""
    t = TABLE if table is None else table
    return [name for name, entry in t.items() if rel in entry.get(role, ())]


def _rule(rule_id: str, flow: str, messages: list[str], key_exprs: Iterable[str]) -> dict[str, Any]:
    return {"id": rule_id, "permission": "allow", "flows": [flow], "messages": messages,
            "key_exprs": sorted(set(key_exprs))}


def access_control(keys: Keys, table: Mapping[str, Mapping[str, Any]] | None = None) -> dict[str, Any]:
    """The router's `access_control` config for `table` (default TABLE): default deny, one
    subject per identity (by username), the rules each identity's roles need."""
    t = TABLE if table is None else table
    check_table(t)
    root = keys.root

    def full(rels: Iterable[str]) -> list[str]:
        return [f"{root}/{r}" for r in rels]

    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for name, entry in t.items():
        mine = identity_rules(name, keys, full(entry.get("pub", ())), full(entry.get("sub", ())),
                              full(entry.get("queryable", ())), full(entry.get("get", ())),
                              bool(entry.get("watch")))
        mine += ros_rules(name, entry.get("ros") or {})
        rules.extend(mine)
        subjects.append({"id": name, "usernames": [name]})
        policies.append({"rules": [r["id"] for r in mine], "subjects": [name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def identity_rules(name: str, home: Keys, pub: list[str], sub: list[str], qbl: list[str], get: list[str],
                   watch: bool, *, token_name: str | None = None,
                   health_of: Iterable[Keys] = ()) -> list[dict[str, Any]]:
    """The allow rules (ids `<name>.<what>`) of one identity: its roles on the full key
    expressions given, its own liveliness token and heartbeat under `home`
    (`alive/<token_name>`, `health/<token_name>`; token_name defaults to name), with
    `watch` home's alive/* and health/*, and the health/* of every root in `health_of` (a
    fleet's per-host stall watchdog). A fleet (deploy/fleet.py) gives one identity keys of
    several robots this way."""
    own = token_name or name
    mine: list[dict[str, Any]] = []
    token = [home.alive(own)]
    health = [home.health(own)]
    watch_keys = [home.alive_all] if watch else []
    heartbeats = ([home.health_all] if watch else []) + [k.health_all for k in health_of]
    # what the session may send (ingress at the router)
    if pub:
        mine.append(_rule(f"{name}.pub", "ingress", ["put", "delete"], pub))
    if sub:
        mine.append(_rule(f"{name}.sub", "ingress", ["declare_subscriber"], sub))
    if qbl:
        mine.append(_rule(f"{name}.queryable", "ingress", ["declare_queryable", "reply"], qbl))
    if get:
        mine.append(_rule(f"{name}.get", "ingress", ["query"], get))
    mine.append(_rule(f"{name}.token", "ingress", ["liveliness_token"], token))
    mine.append(_rule(f"{name}.health", "ingress", ["put"], health))
    # the watchers subscribe to health/* as one key expression: the declaration must reach
    # every publisher of a heartbeat (write-side filtering), so it is delivered on the pattern
    mine.append(_rule(f"{name}.health.in", "egress", ["declare_subscriber"], [home.health_all]))
    if watch_keys:
        mine.append(_rule(f"{name}.watch", "ingress", ["declare_liveliness_subscriber", "liveliness_query"],
                          watch_keys))
    if heartbeats:
        mine.append(_rule(f"{name}.watch.health", "ingress", ["declare_subscriber"], heartbeats))
        mine.append(_rule(f"{name}.watch.health.in", "egress", ["put"], heartbeats))
    # what the router may deliver to it (egress). A publisher (getter) must learn of the
    # subscribers (queryables) on its keys: a Zenoh client stops sending puts for which it
    # saw no subscriber declaration (write-side filtering; checked with zenoh 1.10.2).
    if pub:
        mine.append(_rule(f"{name}.pub.in", "egress", ["declare_subscriber"], pub))
    if get:
        mine.append(_rule(f"{name}.get.decl", "egress", ["declare_queryable"], get))
    if sub:
        mine.append(_rule(f"{name}.sub.in", "egress", ["put", "delete"], sub))
    if qbl:
        mine.append(_rule(f"{name}.queryable.in", "egress", ["query"], qbl))
    if get:
        mine.append(_rule(f"{name}.get.in", "egress", ["reply"], get))
    if watch_keys:
        mine.append(_rule(f"{name}.watch.in", "egress", ["liveliness_token"], watch_keys))
    return mine


def _write_private(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.chmod(path, 0o600)  # also when the file existed with wider bits


def write_auth_dir(directory: str | Path, names: Iterable[str], keys: Keys | None = None,
                   table: Mapping[str, Mapping[str, Any]] | None = None, *, acl: bool = True,
                   default: str | None = None) -> dict[str, str]:
    """Fresh credentials for `names` (+ the router) in `directory` (0700; files 0600):
    users.txt, credentials.json and, with `acl`, acl.json generated from `table`.
    `default` names the identity a session without its own entry uses (tests only).
    Returns {name: password}."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    os.chmod(d, 0o700)
    users = {ROUTER_USER: secrets.token_urlsafe(24)}
    for name in names:
        Keys().alive(name)
        users[name] = secrets.token_urlsafe(24)  # [A-Za-z0-9_-]: never a ':' or a newline
    _write_private(d / "users.txt", "".join(f"{u}:{p}\n" for u, p in users.items()))
    _write_private(d / "credentials.json", json.dumps({"users": users, "default": default}, indent=1))
    if acl:
        _write_private(d / "acl.json", json.dumps(access_control(keys or Keys(), table), indent=1))
    elif (d / "acl.json").exists():
        (d / "acl.json").unlink()
    return users


# The loop's direct (peer) links under the ACL. Zenoh 1.10.2 knows the usrpwd username of a link
# only on the side that accepted it; on the side that dialed, no subject with `usernames` matches,
# and a subject without them matches every link (subjects add up). So each peer accepts links on a
# protocol of its own, dials the others only on theirs (and the router on tcp), and its ACL tells
# the two apart by link protocol: a link on its own protocol is one it accepted (the dialer's
# username is known: that identity's rules of the table, default deny); a link on any other one it
# dialed itself, to an endpoint the supervisor gave it (the router, whose ACL has filtered what it
# forwards, or a higher-ranked loop peer): allowed. Gossip is off on such a peer, so it never dials
# an endpoint it merely heard of.
PEER_PROTOCOLS = ("ws", "unixsock-stream")  # accepted by the 2nd, 3rd peer of a loop; the 1st listens on none
LINK_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream")


def peer_access_control(keys: Keys, table: Mapping[str, Mapping[str, Any]], accepts: str,
                        callers: Iterable[str]) -> dict[str, Any]:
    """The `access_control` of a loop peer that accepts links on protocol `accepts` from the
    identities `callers` (each with its rules of `table`, like the router's), everything it dialed
    on another protocol allowed; anyone else on `accepts` (the router's user included) is denied."""
    check_table(table)
    if accepts not in LINK_PROTOCOLS or accepts == "tcp":
        raise ValueError(f"acl: a peer accepts on one of {PEER_PROTOCOLS}, not {accepts!r}")
    dialed = [p for p in LINK_PROTOCOLS if p != accepts]
    everything = ["put", "delete", "declare_subscriber", "declare_queryable", "query", "reply", "liveliness_token",
                  "declare_liveliness_subscriber", "liveliness_query"]
    rules: list[dict[str, Any]] = [{"id": "dialed", "permission": "allow", "flows": ["ingress", "egress"],
                                    "messages": everything, "key_exprs": ["**"]}]
    subjects: list[dict[str, Any]] = [{"id": "dialed", "link_protocols": dialed}]
    policies: list[dict[str, Any]] = [{"rules": ["dialed"], "subjects": ["dialed"]}]
    root = keys.root
    for name in callers:
        entry = table[name]
        pub, sub, qbl, get = ([f"{root}/{r}" for r in entry.get(role, ())] for role in ROLES)
        mine = identity_rules(name, keys, pub, sub, qbl, get, bool(entry.get("watch")))
        rules.extend(mine)
        subjects.append({"id": name, "usernames": [name], "link_protocols": [accepts]})
        policies.append({"rules": [r["id"] for r in mine], "subjects": [name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}
