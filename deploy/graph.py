"""The graph file of the supervisor: its typed records and its loader (deploy/graph.toml).

    python -m deploy.graph schema              # the file format's JSON schema (deploy/schema.py's model)
    python -m deploy.graph check FILE [--set key=value ...]   # load and check a graph file

Holds GraphError, the records the supervisor runs from (Backoff, ServiceSpec, Graph), and
`load_graph` with its checks (merge_defaults, check_keys, parse_stall): it reads the TOML, checks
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

Placeholders in args/env: {zenoh_connect} {robot} {prefix} {log_dir} {root} and every var.
--set key=value overrides a var (or robot / prefix).
"""

from __future__ import annotations

import argparse
import json
import string
import sys
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from deploy.schema import DEFAULT_FIELDS, SECTIONS, SERVICE_FIELDS, STALL_FIELDS, json_schema
from shared.osutil import free_port
from shared.wire.keys import Keys
from shared.wire.stall import StallRule

ROOT = Path(__file__).resolve().parents[1]
RESTART_POLICIES = ("always", "on-failure", "never")
KEY_ROLES = ("pubs", "subs", "queryables", "gets")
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


AUTH_MODES = ("acl", "usrpwd", "off")
REALTIME_MODES = ("on", "off")  # the var `realtime`: "on" applies the services' rt_priority
# The router carries every loop message: above the loop's services (50), below the robot itself
# (the simulator, 60: it is the one that brakes on stale commands).
ROUTER_RT_PRIORITY = 55
AUTH_DIR = "zenoh-auth"
PEERS_FILE = "peers.txt"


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
    if manage_router:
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
        head = [sys.executable, "-m", module] if module else [str(c) for c in command]
        cmd = [*head, *(_fill(str(a), values, f"{w} args") for a in args)]
        env_f = {str(k): _fill(str(v), values, f"{w} env {k}") for k, v in env.items()}
        service_keys = check_keys(s, w)
        services.append(ServiceSpec(
            name=name, command=cmd, env=env_f, keys=service_keys,
            restart=restart, max_restarts=max_restarts, backoff=backoff,
            alive_timeout_s=float(_get(s, "alive_timeout_s", (int, float), alive_timeout, w)),
            doc=str(s.get("doc", "")), stall=parse_stall(s, service_keys, w), nice=nice, spare=spare,
            rt_priority=rt_priority if realtime == "on" else 0,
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

    if manage_router:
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
    running = {s.name for s in services if s.name != ROUTER}
    peers = tuple(n for n in peers if n in running)  # those of this variant and --only
    if peers and not manage_router:
        raise GraphError(f"{where} [zenoh]: peers need the supervisor's own router (router = true)")
    return Graph(path=path, robot=robot, prefix=prefix, endpoint=endpoint, router_listen=listen,
                 router_config=config_file, vars=vars_, services=services, alive_timeout_s=alive_timeout,
                 stop_grace_s=stop_grace,
                 lost_kill_s=lost_kill, auth=auth, auth_dir=auth_dir, peers=peers,
                 peer_endpoints={n: f"tcp/127.0.0.1:{free_port()}" for n in peers})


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
