"""The graph file of the supervisor: its loader (deploy/graph.toml, and a fleet graph's hosts).

    python -m deploy.graph schema              # the file format's JSON schema (deploy/schema.py's model)
    python -m deploy.graph check FILE [--set key=value ...]   # load and check a graph file

Holds `load_graph` with its checks (merge_defaults, check_keys, parse_stall, load_hosts) and a
fleet graph's per-host processes (host_processes); the records it makes (Graph, ServiceSpec,
HostSpec, Backoff, GraphError) are deploy/records.py's. It reads the TOML, checks
every field (the field names are those of deploy/schema.py's model), resolves ports and
placeholders and applies `when`, --only and --set. The file's format:

    [graph]   robot, prefix, alive_timeout_s, stop_grace_s, lost_kill_s
    [zenoh]   router (bool), listen, connect (external router when router = false), config_file,
              auth = "acl" (default: per-run credentials + the access control of shared.wire.acl)
              | "usrpwd" (credentials only) | "off" (an open bus; tests of the supervisor only),
              peers = [names]: services that run as Zenoh peers, linked to each other directly
              (the router stays for discovery and everyone else; docs/design/loop.md); --set peers=a,b;
              a peer that this variant (when) or --only does not run is left out
    [vars]    free placeholders for args/env; a var named *_port set to 0 gets a free port
    [defaults] restart, max_restarts, backoff, alive_timeout_s, env: what every [[service]]
               gets unless it states its own (a service's env is merged over the default env)
    [[service]] name, module | command, args, env, restart, max_restarts, when ("var=value" or
                "var!=value": run it only then, a graph variant),
                backoff = {initial_s, max_s}, alive_timeout_s, doc,
                stall = {input?, output?, after_s, startup_s?} (keys as in pubs/subs),
                nice (0-19; services off the control loop run niced so the loop wins the CPU),
                rt_priority (1-99: SCHED_FIFO for the loop's processes while the var realtime = "on";
                their background threads drop it, services.common.background_thread; docs/design/loop.md),
                spare (bool, module services: a warm spare, deploy/spare.py, imported and waiting,
                takes over the next restart; the graph keeps one for simulator, safety, controller),
                pubs, subs, queryables, gets: the keys it uses, relative to <prefix>/<robot>/,
                each a key of shared.wire.keys.Keys.RELATIVE (checked at load; docs/reference/wire.md)

    [fleet]   a fleet graph (deploy/fleet.py writes one): site, robots, netns, router_rt_priority,
              rate_hz, model, scene, starts, goals
    [[host]]  name, netns, address, port (0: a free one), link (the host its router dials); with
              hosts, every service names its `host`, `robot` (its bus root) and `role` (its bus
              identity <robot>.<role>); the supervisor runs <host>.router and <host>.watchdog on each

Placeholders in args/env: {zenoh_connect} (a fleet service: its host's router) {robot} {prefix}
{log_dir} {root} and every var. --set key=value overrides a var (or robot / prefix).
"""

from __future__ import annotations

import argparse
import json
import secrets
import string
import sys
import tempfile
import tomllib
from pathlib import Path
from typing import Any

from deploy.records import (
    AUTH_DIR,
    AUTH_MODES,
    REALTIME_MODES,
    ROOT,
    ROUTER,
    ROUTER_RT_PRIORITY,
    Backoff,
    Graph,
    GraphError,
    HostSpec,
    ServiceSpec,
)
from deploy.schema import DEFAULT_FIELDS, FLEET_FIELDS, HOST_FIELDS, SECTIONS, SERVICE_FIELDS, STALL_FIELDS, json_schema
from shared.osutil import free_port
from shared.wire.acl import PEER_PROTOCOLS
from shared.wire.keys import Keys
from shared.wire.stall import StallRule

RESTART_POLICIES = ("always", "on-failure", "never")
KEY_ROLES = ("pubs", "subs", "queryables", "gets")


def _when(expr: str, vars_: dict[str, str], where: str) -> bool:
    """A service's `when = "var=value"` (or "var!=value"): run it only then (a graph variant,
    e.g. loop = "fused" runs the fused safety+controller instead of the two)."""
    neg = "!=" in expr
    var, sep, value = expr.partition("!=" if neg else "=")
    var, value = var.strip(), value.strip()
    if not sep or not var:
        raise GraphError(f"{where}: when = {expr!r}: expected \"var=value\" or \"var!=value\"")
    if var not in vars_:
        raise GraphError(f"{where}: when = {expr!r}: {var!r} is not a var (vars: {', '.join(sorted(vars_))})")
    return (vars_[var] == value) != neg


# ----------------------------------------------------------------------------- loading


def _with_free_port(endpoint: str) -> str:
    """tcp/127.0.0.1:0 -> tcp/127.0.0.1:<a free port> (the router needs a known port)."""
    head, sep, port = endpoint.rpartition(":")
    if sep and port == "0":
        return f"{head}:{free_port()}"
    return endpoint


def _get(table: dict, key: str, typ: type | tuple, default: Any, where: str) -> Any:
    """table[key] if present (checked against `typ`; a bool is not a number), else default."""
    if key not in table:
        return default
    value = table[key]
    types = typ if isinstance(typ, tuple) else (typ,)
    if not isinstance(value, types) or (isinstance(value, bool) and bool not in types):
        names = " or ".join(t.__name__ for t in types)
        raise GraphError(f"{where}: {key} must be {names}, got {value!r}")
    return value


def _fill(text: str, values: dict[str, str], where: str) -> str:
    for _, name, _, _ in string.Formatter().parse(text):
        if name is not None and name not in values:
            raise GraphError(f"{where}: unknown placeholder {{{name}}} (known: {', '.join(sorted(values))})")
    try:
        return text.format_map(values)
    except (ValueError, IndexError, KeyError) as e:
        raise GraphError(f"{where}: bad placeholder in {text!r}: {e}") from e


def merge_defaults(defaults: dict[str, Any], service: dict[str, Any], where: str) -> dict[str, Any]:
    """The service table with every [defaults] field it does not state; env is merged
    (the service's variables over the defaults')."""
    out = {**{k: v for k, v in defaults.items() if k != "env"}, **service}
    if "env" in defaults:
        d_env = _get(defaults, "env", dict, {}, f"{where} [defaults]")
        out["env"] = {**d_env, **_get(service, "env", dict, {}, where)}
    return out


def check_keys(service: dict[str, Any], where: str) -> dict[str, list[str]]:
    """pubs/subs/queryables/gets of a service entry, each a list of keys relative to
    <prefix>/<robot>/ that shared.wire.keys.Keys names (Keys.RELATIVE). Raises GraphError."""
    known = set(Keys.RELATIVE.values())
    out: dict[str, list[str]] = {}
    for role in KEY_ROLES:
        keys = _get(service, role, list, [], where)
        for k in keys:
            if not isinstance(k, str) or k not in known:
                raise GraphError(f"{where}: {role}: {k!r} is not a key of shared.wire.keys.Keys "
                                 f"(known: {', '.join(sorted(known))})")
        if keys:
            out[role] = list(keys)
    return out


def parse_stall(service: dict[str, Any], keys: dict[str, list[str]], where: str) -> StallRule | None:
    """The `stall = {input?, output?, after_s, startup_s?}` table of a service entry: input one of
    its subs, output one of its pubs. Raises GraphError."""
    t = _get(service, "stall", dict, None, where)
    if t is None:
        return None
    w = f"{where} stall"
    extra = sorted(set(t) - set(STALL_FIELDS))
    if extra:
        raise GraphError(f"{w}: unknown field {extra[0]!r} (allowed: {', '.join(STALL_FIELDS)})")
    after = float(_get(t, "after_s", (int, float), None, w) or 0.0)
    startup = float(_get(t, "startup_s", (int, float), 30.0, w))
    if not after > 0 or not startup > 0:
        raise GraphError(f"{w}: after_s and startup_s must be > 0")
    inp, out = _get(t, "input", str, None, w), _get(t, "output", str, None, w)
    if inp is not None and inp not in keys.get("subs", []):
        raise GraphError(f"{w}: input {inp!r} is not one of its subs")
    if out is not None and out not in keys.get("pubs", []):
        raise GraphError(f"{w}: output {out!r} is not one of its pubs")
    if inp is not None and out is None:
        raise GraphError(f"{w}: an input needs an output")
    return StallRule(after_s=after, input=inp, output=out, startup_s=startup)


def load_hosts(data: dict[str, Any], where: str, prefix: str) -> tuple[tuple[HostSpec, ...], dict[str, Any]]:
    """The [[host]] entries (each with its router's endpoint; port 0: a free port) and the [fleet]
    table of a fleet graph; ((), {}) for a graph without hosts. Raises GraphError."""
    entries, fleet = data.get("host", []), data.get("fleet", {})
    if not isinstance(entries, list) or not isinstance(fleet, dict):
        raise GraphError(f"{where}: [[host]] must be an array of tables and [fleet] a table")
    if not entries:
        return (), {}
    extra = sorted(set(fleet) - set(FLEET_FIELDS))
    if extra:
        raise GraphError(f"{where} [fleet]: unknown field {extra[0]!r} (allowed: {', '.join(FLEET_FIELDS)})")
    hosts: list[HostSpec] = []
    for i, h in enumerate(entries):
        w = f"{where} host #{i + 1}"
        if not isinstance(h, dict) or sorted(set(h) - set(HOST_FIELDS)):
            raise GraphError(f"{w}: a table of {', '.join(HOST_FIELDS)}")
        name = _get(h, "name", str, "", w)
        try:
            Keys(name, prefix)
        except ValueError as e:
            raise GraphError(f"{w}: {e}") from e
        link = _get(h, "link", str, "", w)
        if name in {x.name for x in hosts} or (link and link not in {x.name for x in hosts}):
            raise GraphError(f"{w}: a duplicate name, or a link {link!r} to no host before it")
        port = _get(h, "port", int, 0, w) or free_port()
        hosts.append(HostSpec(name=name, netns=_get(h, "netns", str, "", w), link=link,
                              endpoint=f"tcp/{_get(h, 'address', str, '127.0.0.1', w)}:{port}"))
    return tuple(hosts), fleet


def peer_endpoints(peers: tuple[str, ...], acl_dir: Path | None, where: str) -> dict[str, str]:
    """Each loop peer's listener. Without the ACL: a loopback tcp port each (a full mesh). Under the
    ACL (shared.wire.acl.peer_access_control): in the order of `peers`, the first listens on none
    (""), the next ones on a protocol of their own (PEER_PROTOCOLS: ws, then a unix socket in the
    0700 auth dir); each dials only the ones after it."""
    if acl_dir is None:
        return {n: f"tcp/127.0.0.1:{free_port()}" for n in peers}
    if len(peers) > len(PEER_PROTOCOLS) + 1:
        raise GraphError(f"{where} [zenoh]: peers: at most {len(PEER_PROTOCOLS) + 1} run as peers under "
                         f"auth = \"acl\", got {len(peers)} ({', '.join(peers)})")
    sock_dir = acl_dir  # a unix socket's path has at most 107 bytes: a short private dir for a long one
    if len(str(acl_dir)) > 80:
        sock_dir = Path(tempfile.gettempdir()) / f"splatpilot-{secrets.token_hex(6)}"
    eps = {"ws": lambda n: f"ws/127.0.0.1:{free_port()}",
           "unixsock-stream": lambda n: f"unixsock-stream/{sock_dir / n}.sock"}
    return {n: "" if i == 0 else eps[PEER_PROTOCOLS[i - 1]](n) for i, n in enumerate(peers)}


def load_graph(path: str | Path, log_dir: str | Path, overrides: dict[str, str] | None = None,
               only: list[str] | None = None) -> Graph:
    """Read and check a graph file; resolve ports and placeholders. Raises GraphError."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise GraphError(f"{path}: {e}") from e
    where = str(path)
    overrides = dict(overrides or {})
    g = data.get("graph", {})
    z = data.get("zenoh", {})
    raw_vars = data.get("vars", {})
    for name, table in (("graph", g), ("zenoh", z), ("vars", raw_vars)):
        if not isinstance(table, dict):
            raise GraphError(f"{where}: [{name}] must be a table")
    defaults = data.get("defaults", {})
    if not isinstance(defaults, dict):
        raise GraphError(f"{where}: [defaults] must be a table")
    extra_defaults = sorted(set(defaults) - set(DEFAULT_FIELDS))
    if extra_defaults:
        raise GraphError(f"{where} [defaults]: unknown field {extra_defaults[0]!r} "
                         f"(allowed: {', '.join(DEFAULT_FIELDS)})")
    unknown = sorted(set(data) - set(SECTIONS))
    if unknown:
        raise GraphError(f"{where}: unknown section [{unknown[0]}]")

    robot = str(overrides.pop("robot", _get(g, "robot", str, "r0", f"{where} [graph]")))
    prefix = str(overrides.pop("prefix", _get(g, "prefix", str, "splatpilot", f"{where} [graph]")))
    try:  # Keys validates robot/prefix/service names the same way the wire does
        keys = Keys(robot, prefix)
    except ValueError as e:
        raise GraphError(f"{where} [graph]: {e}") from e
    alive_timeout = float(_get(g, "alive_timeout_s", (int, float), 30.0, f"{where} [graph]"))
    stop_grace = float(_get(g, "stop_grace_s", (int, float), 5.0, f"{where} [graph]"))
    lost_kill = float(_get(g, "lost_kill_s", (int, float), 15.0, f"{where} [graph]"))

    manage_router = bool(_get(z, "router", bool, True, f"{where} [zenoh]"))
    config_file = _get(z, "config_file", str, None, f"{where} [zenoh]")
    auth = _get(z, "auth", str, "acl", f"{where} [zenoh]")
    if auth not in AUTH_MODES:
        raise GraphError(f"{where} [zenoh]: auth = {auth!r}: expected one of {', '.join(AUTH_MODES)}")
    if not manage_router:
        auth = "off"  # an external router brings its own credentials (SPLATPILOT_ZENOH_USER/_PASSWORD)
    auth_dir = Path(log_dir).resolve() / AUTH_DIR if auth != "off" else None
    if "peers" in overrides:
        peers_raw: object = [n.strip() for n in str(overrides.pop("peers")).split(",") if n.strip()]
    else:
        peers_raw = _get(z, "peers", list, [], f"{where} [zenoh]")
    if not isinstance(peers_raw, list) or not all(isinstance(n, str) for n in peers_raw):
        raise GraphError(f"{where} [zenoh]: peers = {peers_raw!r}: expected a list of service names")
    peers = tuple(dict.fromkeys(peers_raw))
    hosts, fleet = load_hosts(data, where, prefix)
    by_host = {h.name: h for h in hosts}
    if hosts and (not manage_router or peers or auth == "usrpwd"):
        raise GraphError(f"{where} [zenoh]: a graph with hosts runs its own routers (router = true), "
                         "without peers, with auth \"acl\" or \"off\"")
    if hosts:
        listen, endpoint = None, hosts[0].endpoint
    elif manage_router:
        listen = _with_free_port(_get(z, "listen", str, "tcp/127.0.0.1:0", f"{where} [zenoh]"))
        endpoint = listen.replace("0.0.0.0", "127.0.0.1").replace("[::]", "127.0.0.1")
    else:
        listen = None
        endpoint = _get(z, "connect", str, None, f"{where} [zenoh]")
        if not endpoint:
            raise GraphError(f"{where} [zenoh]: router = false needs connect = \"tcp/<host>:<port>\"")

    unknown_sets = sorted(set(overrides) - set(raw_vars))
    if unknown_sets:
        raise GraphError(f"--set {unknown_sets[0]}: not a var of {where} (vars: {', '.join(sorted(raw_vars))})")
    vars_: dict[str, str] = {}
    for name, value in raw_vars.items():
        value = overrides.get(name, value)
        if name.endswith("_port") and str(value) == "0":
            value = free_port()
        vars_[name] = str(value).lower() if isinstance(value, bool) else str(value)
    realtime = vars_.get("realtime", "off")
    if realtime not in REALTIME_MODES:
        raise GraphError(f"{where} [vars]: realtime = {realtime!r}: expected one of {', '.join(REALTIME_MODES)}")
    values = {**vars_, "zenoh_connect": endpoint, "robot": robot, "prefix": prefix,
              "log_dir": str(Path(log_dir).resolve()), "root": str(ROOT)}

    entries = data.get("service", [])
    if not isinstance(entries, list):
        raise GraphError(f"{where}: [[service]] must be an array of tables")
    services: list[ServiceSpec] = []
    seen: set[str] = {ROUTER} if manage_router else set()
    skipped: dict[str, str] = {}  # services whose `when` is false in this run: their condition
    for i, s in enumerate(entries):
        w = f"{where} service #{i + 1}"
        if not isinstance(s, dict):
            raise GraphError(f"{w}: must be a table")
        name = _get(s, "name", str, None, w)
        if not name:
            raise GraphError(f"{w}: name is required")
        w = f"{where} service {name!r}"
        try:
            keys.alive(name)
        except ValueError as e:
            raise GraphError(f"{w}: {e}") from e
        if name in seen:
            raise GraphError(f"{w}: duplicate name" + (" (router is the supervisor's own)" if name == ROUTER else ""))
        seen.add(name)
        extra = sorted(set(s) - SERVICE_FIELDS)
        if extra:
            hint = " (keys became pubs/subs/queryables/gets)" if extra[0] == "keys" else ""
            raise GraphError(f"{w}: unknown field {extra[0]!r}{hint}")
        when = _get(s, "when", str, None, w)
        if when is not None and not _when(when, vars_, w):
            skipped[name] = when
            continue
        s = merge_defaults(defaults, s, w)
        module = _get(s, "module", str, None, w)
        command = _get(s, "command", list, None, w)
        if (module is None) == (command is None):
            raise GraphError(f"{w}: give exactly one of module or command")
        args = _get(s, "args", list, [], w)
        env = _get(s, "env", dict, {}, w)
        restart = _get(s, "restart", str, "always", w)
        if restart not in RESTART_POLICIES:
            raise GraphError(f"{w}: restart must be one of {list(RESTART_POLICIES)}, got {restart!r}")
        max_restarts = _get(s, "max_restarts", int, 5, w)
        if max_restarts < 0:
            raise GraphError(f"{w}: max_restarts must be >= 0")
        b = _get(s, "backoff", dict, {}, w)
        backoff = Backoff(float(_get(b, "initial_s", (int, float), 0.5, f"{w} backoff")),
                          float(_get(b, "max_s", (int, float), 10.0, f"{w} backoff")))
        if not 0 < backoff.initial_s <= backoff.max_s:
            raise GraphError(f"{w}: backoff needs 0 < initial_s <= max_s")
        nice = _get(s, "nice", int, 0, w)
        if not 0 <= nice <= 19:
            raise GraphError(f"{w}: nice must be in [0, 19], got {nice}")
        rt_priority = _get(s, "rt_priority", int, 0, w)
        if not 0 <= rt_priority <= 99:
            raise GraphError(f"{w}: rt_priority must be in [0, 99] (0: normal scheduling), got {rt_priority}")
        spare = _get(s, "spare", bool, False, w)
        if spare and not module:
            raise GraphError(f"{w}: spare needs module (a warm spare imports it)")
        host_name, srv_robot, role = (_get(s, k, str, None, w) for k in ("host", "robot", "role"))
        host = by_host.get(str(host_name))
        if bool(hosts) != (host_name is not None) or (hosts and (host is None or not role or spare)):
            raise GraphError(f"{w}: host = {host_name!r}: with [[host]] entries every service names one of them "
                             "and its role (no spare); without, none")
        srv_robot = srv_robot or robot
        mine = {**values, "robot": srv_robot, "zenoh_connect": host.endpoint} if host else values
        head = [sys.executable, "-m", module] if module else [str(c) for c in command]
        cmd = [*head, *(_fill(str(a), mine, f"{w} args") for a in args)]
        env_f = {str(k): _fill(str(v), mine, f"{w} env {k}") for k, v in env.items()}
        service_keys = check_keys(s, w)
        services.append(ServiceSpec(
            name=name, command=cmd, env=env_f, keys=service_keys,
            restart=restart, max_restarts=max_restarts, backoff=backoff,
            alive_timeout_s=float(_get(s, "alive_timeout_s", (int, float), alive_timeout, w)),
            doc=str(s.get("doc", "")), stall=parse_stall(s, service_keys, w), nice=nice, spare=spare,
            rt_priority=rt_priority if realtime == "on" else 0,
            host=host_name, robot=srv_robot if host else None, user=f"{srv_robot}.{role}" if host else None,
            connect=host.endpoint if host else None, netns=host.netns if host else "",
            ready=None if host is None else "gateway: listening" if role == "gateway" else "ready",
        ))

    in_file = {s.name for s in services} | set(skipped)  # a peer may be a service of another variant
    if only:
        names = {s.name for s in services}
        missing = sorted(set(only) - names)
        if missing and missing[0] in skipped:
            raise GraphError(f"--only {missing[0]}: not run in this graph (when = {skipped[missing[0]]!r})")
        if missing:
            raise GraphError(f"--only {missing[0]}: no such service in {where} (services: {', '.join(sorted(names))})")
        services = [s for s in services if s.name in only]

    if hosts:
        services = host_processes(hosts, fleet, defaults, services, prefix, Path(log_dir).resolve(), auth_dir,
                                  alive_timeout, realtime == "on", where)
    elif manage_router:
        assert listen is not None  # the supervisor's own router listens
        router_args = ["--listen", listen, "--robot", robot, "--prefix", prefix]
        if config_file:
            router_args += ["--zenoh-config", config_file]
        if auth_dir is not None:
            router_args += ["--auth-dir", str(auth_dir)]
        router = ServiceSpec(name=ROUTER, command=[sys.executable, "-m", "services.router", *router_args], env={},
                             keys={}, restart="always", max_restarts=100, backoff=Backoff(0.2, 5.0),
                             alive_timeout_s=alive_timeout, doc="the Zenoh router every service connects to",
                             rt_priority=ROUTER_RT_PRIORITY if realtime == "on" else 0)
        services = [router, *services]
    unknown_peers = sorted(set(peers) - in_file)
    if unknown_peers:
        raise GraphError(f"{where} [zenoh]: peers: {unknown_peers[0]!r} is not a service of this graph")
    running = {s.name for s in services if s.name != ROUTER}  # (a graph with hosts has no peers)
    peers = tuple(n for n in peers if n in running)  # those of this variant and --only
    if peers and not manage_router:
        raise GraphError(f"{where} [zenoh]: peers need the supervisor's own router (router = true)")
    return Graph(path=path, robot=robot, prefix=prefix, endpoint=endpoint, router_listen=listen,
                 router_config=config_file, vars=vars_, services=services, alive_timeout_s=alive_timeout,
                 stop_grace_s=stop_grace,
                 lost_kill_s=lost_kill, auth=auth, auth_dir=auth_dir, peers=peers,
                 peer_endpoints=peer_endpoints(peers, auth_dir if auth == "acl" else None, where), hosts=hosts,
                 fleet=fleet,
                 data=data)


def host_processes(hosts: tuple[HostSpec, ...], fleet: dict[str, Any], defaults: dict[str, Any],
                   services: list[ServiceSpec], prefix: str, log_dir: Path, auth_dir: Path | None,
                   alive_timeout: float, realtime: bool, where: str) -> list[ServiceSpec]:
    """A fleet graph's processes: each host's router (stage 0: h0 first, each dialling its link's;
    its config zenoh-router.<host>.json5 in the log dir), the services (stage 1), each host's stall
    watchdog (stage 2, deploy/watchdog.py: the rules file watchdog.<host>.json; restarted as
    [defaults] says)."""
    auth = ["--auth-dir", str(auth_dir)] if auth_dir is not None else []
    rt = _get(fleet, "router_rt_priority", int, 0, f"{where} [fleet]") if realtime else 0
    routers = [ServiceSpec(
        name=f"{h.name}.{ROUTER}", env={}, keys={}, restart="always", max_restarts=100, backoff=Backoff(0.2, 5.0),
        command=[sys.executable, "-m", "services.router", "--listen", h.endpoint, "--robot", h.name, "--prefix",
                 prefix, "--zenoh-config", str(log_dir / f"zenoh-router.{h.name}.json5"), *auth],
        alive_timeout_s=alive_timeout, doc=f"the Zenoh router of host {h.name}", rt_priority=rt, host=h.name,
        robot=h.name, connect=next((x.endpoint for x in hosts if x.name == h.link), None), netns=h.netns,
        ready="router: listening", stage=0) for h in hosts]
    d = merge_defaults(defaults, {}, f"{where} [defaults]")
    b = d.get("backoff", {})
    dogs = [ServiceSpec(
        name=f"{h.name}.watchdog", env={}, keys={}, restart=str(d.get("restart", "always")),
        max_restarts=int(d.get("max_restarts", 5)), backoff=Backoff(float(b.get("initial_s", 0.5)),
                                                                     float(b.get("max_s", 10.0))),
        command=[sys.executable, "-m", "deploy.watchdog", "--connect", h.endpoint, "--rules",
                 str(log_dir / f"watchdog.{h.name}.json"), "--host", h.name],
        alive_timeout_s=alive_timeout, doc=f"the stall watchdog of host {h.name}", host=h.name, robot=h.name,
        user=f"{h.name}.watchdog", connect=h.endpoint, netns=h.netns, ready="watchdog: ready", stage=2)
        for h in hosts]
    return [*routers, *services, *dogs]


# ----------------------------------------------------------------------------- command line


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m deploy.graph", description="The graph file's schema and checks.")
    sub = ap.add_subparsers(dest="cmd", required=True)
    sub.add_parser("schema", help="print the JSON schema of a graph file (generated from deploy/schema.py)")
    c = sub.add_parser("check", help="load and check a graph file (as the supervisor does)")
    c.add_argument("graph")
    c.add_argument("--log-dir", default="runs/logs", help="where the run would write (placeholder {log_dir})")
    c.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE")
    a = ap.parse_args(argv)
    if a.cmd == "schema":
        print(json.dumps(json_schema(), indent=1))
        return 0
    overrides = dict(item.partition("=")[::2] for item in a.sets)
    try:
        g = load_graph(a.graph, a.log_dir, overrides)
    except GraphError as e:
        print(f"graph: {e}", file=sys.stderr)
        return 2
    print(f"graph: {g.path}: {len(g.services)} services ({', '.join(s.name for s in g.services)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
