"""One helper builds every Zenoh config.

Topology (see deploy/README.md and docs/reference/wire.md): one Zenoh router process
(`python -m services.router`, started by the supervisor) listens on
tcp/127.0.0.1:<port>; every service opens its session in *client* mode connected to
it. Multicast scouting is off, so nothing leaves loopback unless a config file says so.

The loop's services may instead run as *peers* (graph [zenoh] peers, docs/design/loop.md): each
listens on a loopback port of its own and connects to the router and to the other peers (the
supervisor passes their endpoints; gossip, on for peers and the router, off for clients, adds
what it learns), so a loop message crosses one TCP link instead of two. A peer accepts only
sessions that authenticate against SPLATPILOT_ZENOH_PEER_DICTIONARY (the router and the
other loop peers); everyone else still reaches it only through the router and its ACL.
"""

from __future__ import annotations

import json
import os

import zenoh

ENV_CONFIG = "SPLATPILOT_ZENOH_CONFIG"
ENV_CONNECT = "SPLATPILOT_ZENOH_CONNECT"
ENV_LISTEN = "SPLATPILOT_ZENOH_LISTEN"
ENV_MODE = "SPLATPILOT_ZENOH_MODE"
ENV_USER = "SPLATPILOT_ZENOH_USER"
ENV_PASSWORD = "SPLATPILOT_ZENOH_PASSWORD"
ENV_CREDENTIALS = "SPLATPILOT_ZENOH_CREDENTIALS"  # a credentials.json (tests and tools; see shared.wire.acl)
ENV_PEER_DICTIONARY = "SPLATPILOT_ZENOH_PEER_DICTIONARY"  # usrpwd dictionary a peer checks incoming links against
ENV_PEER_ACL = "SPLATPILOT_ZENOH_PEER_ACL"  # a loop peer's access_control json (deploy/credentials.py writes it)


def credentials(user: str | None = None) -> tuple[str, str] | None:
    """The (user, password) a session should authenticate with, or None.

    SPLATPILOT_ZENOH_USER + SPLATPILOT_ZENOH_PASSWORD (what the supervisor gives each
    service) win; else, with SPLATPILOT_ZENOH_CREDENTIALS naming a credentials.json
    ({"users": {name: password}, "default": name | null}, written by
    shared.wire.acl.write_auth_dir), the entry of `user` (or the file's default identity).
    """
    env_user, env_pw = os.environ.get(ENV_USER), os.environ.get(ENV_PASSWORD)
    if env_user and env_pw is not None:
        return env_user, env_pw
    path = os.environ.get(ENV_CREDENTIALS)
    if not path:
        return None
    try:
        with open(path) as f:
            data = json.load(f)
        users = data["users"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{ENV_CREDENTIALS}={path!r}: not a credentials file: {e}") from e
    name = user if user is not None and user in users else data.get("default")
    if name is None or name not in users:
        return None
    return str(name), str(users[name])


def add_credentials(cfg: zenoh.Config, user: str | None = None) -> bool:
    """Put `credentials(user)` into `cfg` (transport.auth.usrpwd) unless it names a user
    already. Returns whether the config now carries a user."""
    if json.loads(cfg.get_json("transport/auth/usrpwd/user")) is not None:
        return True
    cred = credentials(user)
    if cred is None:
        return False
    cfg.insert_json5("transport/auth/usrpwd/user", json.dumps(cred[0]))
    cfg.insert_json5("transport/auth/usrpwd/password", json.dumps(cred[1]))
    return True




def _env_list(name: str) -> list[str] | None:
    raw = os.environ.get(name)
    if raw is None or not raw.strip():
        return None
    return [e.strip() for e in raw.split(",") if e.strip()]


def zenoh_config(
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    mode: str | None = None,
    config_file: str | None = None,
    *,
    lease_ms: int | None = None,
    connect_timeout_ms: int = 10_000,
    user: str | None = None,
) -> zenoh.Config:
    """The one Zenoh config builder of every splatpilot process.

    Precedence, highest first: the environment (SPLATPILOT_ZENOH_CONNECT / _LISTEN:
    comma-separated endpoints), the arguments, the config file (`config_file`, or
    SPLATPILOT_ZENOH_CONFIG which replaces it), built-in defaults. The mode is the
    argument, else SPLATPILOT_ZENOH_MODE, else the file's, else the default below.

    Without a file the defaults are loopback-only: multicast scouting off, gossip on only
    for peers and the router (see above),
    a client waits up to `connect_timeout_ms` for its router and retries (50 ms
    doubling to 1 s), and reconnects by itself if the router restarts. `mode` None
    means "client" when only `connect` is given, else "peer"; the router process
    passes mode="router". `lease_ms` lowers how long a hung (not killed) peer keeps
    its liveliness token (Zenoh's default is 10 s).

    Authentication: `credentials(user)` (SPLATPILOT_ZENOH_USER/_PASSWORD, else the entry of
    `user` in SPLATPILOT_ZENOH_CREDENTIALS) goes into transport.auth.usrpwd, unless the file
    names a user already. `ServiceNode` adds its own name's entry when none was added here.
    The router's side (dictionary file, access control) is services.router's.
    """
    path = os.environ.get(ENV_CONFIG) or config_file
    if path:
        try:
            cfg = zenoh.Config.from_file(path)
        except Exception as e:  # zenoh raises ZError with the parser's message
            raise ValueError(f"zenoh config file {path!r}: {e}") from e
    else:
        cfg = zenoh.Config()
        cfg.insert_json5("scouting/multicast/enabled", "false")
        cfg.insert_json5("connect/timeout_ms", json.dumps({"router": -1, "peer": -1, "client": connect_timeout_ms}))
        cfg.insert_json5(
            "connect/retry",
            json.dumps({"period_init_ms": 50, "period_max_ms": 1000, "period_increase_factor": 2}),
        )
    connect = _env_list(ENV_CONNECT) or connect
    listen = [] if os.environ.get(ENV_LISTEN) == "none" else (_env_list(ENV_LISTEN) or listen)
    if mode is None:
        mode = os.environ.get(ENV_MODE) or None
    if connect is not None:
        cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen is not None:
        cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if mode is None and not path:
        mode = "client" if connect and not listen else "peer"
    if mode is not None:
        if mode not in ("peer", "client", "router"):
            raise ValueError(f"mode: expected 'peer', 'client' or 'router', got {mode!r}")
        cfg.insert_json5("mode", json.dumps(mode))
    if not path:
        # gossip (one hop, not multihop) lets co-located peers find each other through the router
        cfg.insert_json5("scouting/gossip/enabled", json.dumps(mode in ("peer", "router")))
        cfg.insert_json5("scouting/gossip/multihop", "false")
    dictionary = os.environ.get(ENV_PEER_DICTIONARY)
    if mode == "peer" and dictionary:
        cfg.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(dictionary))
    peer_acl = os.environ.get(ENV_PEER_ACL)
    if mode == "peer" and peer_acl:  # the loop peer's own ACL (shared.wire.acl.peer_access_control)
        try:
            with open(peer_acl) as f:
                cfg.insert_json5("access_control", json.dumps(json.load(f)))
        except (OSError, ValueError) as e:
            raise ValueError(f"{ENV_PEER_ACL}={peer_acl!r}: not an access_control file: {e}") from e
        # it dials the endpoints it was given, never one it heard of (the ACL trusts what it dialed)
        cfg.insert_json5("scouting/gossip/enabled", "false")
    # Zenoh's shared memory is off in every splatpilot session, a config file's too. Its
    # transport optimisation (on by default) puts every message above ~3 KB (observations,
    # map chunks) in a 16 MiB pool per process; each receiver, the router first, maps and
    # locks the pool of every process that ever sent it one and never lets go: +19 MB in the
    # router per restart of a sender (zenoh 1.9 and 1.10.2; eclipse-zenoh/zenoh#2787), the
    # memory steps of the chaos soak (docs/decisions/0004-shared-memory-off.md). The loop's messages (~270 B) are below
    # the threshold: SHM never made them faster (benchmarks/pingpong.py).
    cfg.insert_json5("transport/shared_memory/enabled", "false")
    if lease_ms is not None:
        cfg.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
    if mode != "router" and (user is not None or os.environ.get(ENV_USER)):
        add_credentials(cfg, user)  # else ServiceNode.open adds its own name's entry
    return cfg


