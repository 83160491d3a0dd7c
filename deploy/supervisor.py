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

Graph file (see deploy/graph.toml):

    [graph]   robot, prefix, alive_timeout_s, stop_grace_s, lost_kill_s
    [zenoh]   router (bool), listen, connect (external router when router = false), config_file,
              auth = "acl" (default: per-run credentials + the access control of shared.wire.acl)
              | "usrpwd" (credentials only) | "off" (an open bus; tests of the supervisor only),
              peers = [names]: services that run as Zenoh peers, linked to each other directly
              (the router stays for discovery and everyone else; docs/loop.md); --set peers=a,b;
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
                their background threads drop it, services.common.background_thread; docs/loop.md),
                spare (bool, module services: a warm spare, deploy/spare.py, imported and waiting,
                takes over the next restart; the graph keeps one for simulator, safety, controller),
                pubs, subs, queryables, gets: the keys it uses, relative to <prefix>/<robot>/,
                each a key of shared.wire.keys.Keys.RELATIVE (checked at load; docs/wire.md)

Placeholders in args/env: {zenoh_connect} {robot} {prefix} {log_dir} {root} and every var.
--set key=value overrides a var (or robot / prefix).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import queue
import signal
import socket
import string
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

from shared.wire.stall import (  # noqa: F401  # the stall constants, re-exported for the tests and docs
    BUS_GAP_S,
    BUS_RETURN_GRACE_S,
    INPUT_RUN_GAP_S,
    WARMUP_AFTER_S,
    StallRule,
    StallWatch,
)

ROOT = Path(__file__).resolve().parents[1]
RESTART_POLICIES = ("always", "on-failure", "never")
KEY_ROLES = ("pubs", "subs", "queryables", "gets")
DEFAULT_FIELDS = ("restart", "max_restarts", "backoff", "alive_timeout_s", "env")
ROUTER = "router"
EXIT_CONFIG = 78  # a service's configuration error (services.common.EXIT_CONFIG): never restarted
CONFIG_ERROR_LINES = 12  # log lines printed with a configuration error

log = logging.getLogger("splatpilot.supervisor")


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


def acl_table(services: list[ServiceSpec]) -> dict[str, dict[str, Any]]:
    """The ACL table of a graph run: shared.wire.acl.TABLE for the services it names (the one
    key table), and for any other service what its graph entry declares (pubs/subs/queryables/
    gets; a sub on alive/* is a liveliness watch); plus the supervisor and operator identities."""
    from shared.wire.acl import TABLE

    role_of = {"pubs": "pub", "subs": "sub", "queryables": "queryable", "gets": "get"}
    table: dict[str, dict[str, Any]] = {}
    for spec in services:
        if spec.name == ROUTER:
            continue
        if spec.name in TABLE:
            table[spec.name] = TABLE[spec.name]
            continue
        entry: dict[str, Any] = {}
        for role, rels in spec.keys.items():
            for rel in rels:
                if rel.startswith(("alive/", "health/")):
                    entry["watch"] = True
                else:
                    entry.setdefault(role_of[role], []).append(rel)
        table[spec.name] = entry
    table["supervisor"] = TABLE["supervisor"]
    table["operator"] = TABLE["operator"]
    return table


def write_run_credentials(graph: Graph) -> dict[str, str]:
    """Fresh credentials (and the ACL) of this run in graph.auth_dir (0700, files 0600); also
    operator.json, the read-only identity for tools (SPLATPILOT_ZENOH_CREDENTIALS=<it>)."""
    from shared.wire.acl import write_auth_dir
    from shared.wire.keys import Keys

    assert graph.auth_dir is not None
    table = acl_table(graph.services)
    users = write_auth_dir(graph.auth_dir, list(table), Keys(graph.robot, graph.prefix), table,
                           acl=graph.auth == "acl")
    path = graph.auth_dir / "operator.json"
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        json.dump({"users": {"operator": users["operator"]}, "default": "operator"}, f)
    # the peers' own dictionary: a peer lets only the router and the other peers link to it directly
    fd = os.open(graph.auth_dir / PEERS_FILE, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write("".join(f"{n}:{users[n]}\n" for n in (ROUTER, *graph.peers) if n in users))
    return users


# ----------------------------------------------------------------------------- graph file


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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
    from shared.wire.keys import Keys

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
    extra = sorted(set(t) - {"input", "output", "after_s", "startup_s"})
    if extra:
        raise GraphError(f"{w}: unknown field {extra[0]!r} (allowed: input, output, after_s, startup_s)")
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
    unknown = sorted(set(data) - {"graph", "zenoh", "vars", "defaults", "service"})
    if unknown:
        raise GraphError(f"{where}: unknown section [{unknown[0]}]")

    robot = str(overrides.pop("robot", _get(g, "robot", str, "r0", f"{where} [graph]")))
    prefix = str(overrides.pop("prefix", _get(g, "prefix", str, "splatpilot", f"{where} [graph]")))
    from shared.wire.keys import Keys  # validates robot/prefix/service names the same way the wire does

    try:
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
        allowed = {"name", "module", "command", "args", "env", "restart", "max_restarts", "backoff",
                   "alive_timeout_s", "doc", "stall", "nice", "rt_priority", "when", "spare", *KEY_ROLES}
        extra = sorted(set(s) - allowed)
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
        self._rt_refused = False  # the OS refused SCHED_FIFO once: do not ask again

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
        fd, tmp = tempfile.mkstemp(dir=self.log_dir, prefix=".state-")
        with os.fdopen(fd, "w") as f:
            json.dump(state, f, indent=1)
        os.replace(tmp, self.log_dir / "supervisor.state.json")

    def _start(self, c: Child, now: float) -> None:
        spec = c.spec
        c.starts += 1
        if c.log_fh is None:
            c.log_fh = open(self.log_dir / f"{spec.name}.log", "ab")
        c.log_fh.write(f"--- supervisor: start #{c.starts} at {time.strftime('%Y-%m-%d %H:%M:%S')}: "
                       f"{' '.join(spec.command)}\n".encode())
        c.log_fh.flush()
        env = dict(os.environ)
        env.update(PYTHONUNBUFFERED="1", SPLATPILOT_ROBOT=self.graph.robot, SPLATPILOT_PREFIX=self.graph.prefix,
                   SPLATPILOT_LOG_DIR=str(self.log_dir.resolve()), SPLATPILOT_SERVICE=spec.name)
        env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        if spec.name != ROUTER:
            env["SPLATPILOT_ZENOH_CONNECT"] = self.graph.endpoint
        for k in ("SPLATPILOT_ZENOH_USER", "SPLATPILOT_ZENOH_PASSWORD", "SPLATPILOT_ZENOH_CREDENTIALS"):
            env.pop(k, None)  # each service gets its own identity, never the caller's or a file of all
        if spec.name != ROUTER and spec.name in self.credentials:
            env["SPLATPILOT_ZENOH_USER"] = spec.name
            env["SPLATPILOT_ZENOH_PASSWORD"] = self.credentials[spec.name]
        env.pop("SPLATPILOT_ZENOH_PEER_DICTIONARY", None)
        if spec.name in self.graph.peers:  # a peer of the loop: its own loopback port, linked to the others
            # each peer dials the router and every other peer itself (gossip alone left some pairs
            # unlinked when they started together: tests/deploy/test_peers.py); the ports stay the
            # same across restarts
            env["SPLATPILOT_ZENOH_MODE"] = "peer"
            env["SPLATPILOT_ZENOH_LISTEN"] = self.graph.peer_endpoints[spec.name]
            env["SPLATPILOT_ZENOH_CONNECT"] = ",".join(
                [self.graph.endpoint, *(ep for n, ep in self.graph.peer_endpoints.items() if n != spec.name)])
            if self.graph.auth_dir is not None:
                env["SPLATPILOT_ZENOH_PEER_DICTIONARY"] = str(self.graph.auth_dir / PEERS_FILE)
        env.update(spec.env)
        how = ""
        c.popen = self._take_spare(c)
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
            self._nice(c.popen, spec)
            self._realtime(c.popen.pid, spec)
        c.state, c.token, c.started_at = "starting", False, now
        c.alive_since = c.lost_since = c.kill_at = c.kill_reason = None
        c.env = env
        log.info("supervisor: started %s pid=%d (start #%d%s)", spec.name, c.popen.pid, c.starts, how)

    def _nice(self, popen: subprocess.Popen, spec: ServiceSpec) -> None:
        if spec.nice:
            try:  # its main thread, before it starts any other: they inherit it
                os.setpriority(os.PRIO_PROCESS, popen.pid, min(os.getpriority(os.PRIO_PROCESS, 0) + spec.nice, 19))
            except OSError as e:
                log.warning("supervisor: could not set nice %d on %s: %s", spec.nice, spec.name, e)

    def _realtime(self, pid: int, spec: ServiceSpec) -> None:
        """SCHED_FIFO at spec.rt_priority for every thread of pid; the threads it starts later
        inherit it. Refused (no root, CAP_SYS_NICE or rtprio limit): one warning, normal priority."""
        if not spec.rt_priority or self._rt_refused or not hasattr(os, "sched_setscheduler"):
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
            self._rt_refused = True
            log.warning("supervisor: real-time scheduling refused (%s): the loop runs at normal priority "
                        "(needs root, CAP_SYS_NICE or `ulimit -r`; or --set realtime=off; docs/loop.md)", e)

    def _take_spare(self, c: Child) -> subprocess.Popen | None:
        """The child's warm spare, told to go, or None (none, or it died)."""
        spare, c.spare = c.spare, None
        if spare is None or spare.poll() is not None or spare.stdin is None:
            return None
        self._realtime(spare.pid, c.spec)  # before "go": the threads of its session inherit it
        try:
            spare.stdin.write(b"go\n")
            spare.stdin.close()
        except OSError:
            spare.kill()
            return None
        return spare

    def _new_spare(self, c: Child, env: dict[str, str]) -> None:
        """A fresh spare for the next restart (same command and environment; it imports, then waits)."""
        cmd = [sys.executable, "-m", "deploy.spare", *c.spec.command[2:]]  # command = [python, -m, module, *args]
        try:
            c.spare = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=c.log_fh, stderr=subprocess.STDOUT,
                                       stdin=subprocess.PIPE, start_new_session=True)
        except OSError as e:
            log.warning("supervisor: no warm spare for %s: %s", c.spec.name, e)
            c.spare = None
            return
        self._nice(c.spare, c.spec)

    def _drop_spare(self, c: Child) -> None:
        spare, c.spare = c.spare, None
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
                    self._new_spare(c, c.env)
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
        from shared.wire.config import zenoh_config
        from shared.wire.keys import Keys
        from shared.wire.node import ServiceNode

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
            self._drop_spare(c)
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
