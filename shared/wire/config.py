"""One helper builds every Zenoh config.

Topology (see deploy/README.md and docs/wire.md): one Zenoh router process
(`python -m services.router`, started by the supervisor) listens on
tcp/127.0.0.1:<port>; every service opens its session in *client* mode connected to
it. Multicast scouting and gossip are off, so nothing leaves loopback unless a
config file says so.
"""

from __future__ import annotations

import json
import os

import zenoh

ENV_CONFIG = "SPLATPILOT_ZENOH_CONFIG"
ENV_CONNECT = "SPLATPILOT_ZENOH_CONNECT"
ENV_LISTEN = "SPLATPILOT_ZENOH_LISTEN"
ENV_MODE = "SPLATPILOT_ZENOH_MODE"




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
) -> zenoh.Config:
    """The one Zenoh config builder of every splatpilot process.

    Precedence, highest first: the environment (SPLATPILOT_ZENOH_CONNECT / _LISTEN:
    comma-separated endpoints), the arguments, the config file (`config_file`, or
    SPLATPILOT_ZENOH_CONFIG which replaces it), built-in defaults. The mode is the
    argument, else SPLATPILOT_ZENOH_MODE, else the file's, else the default below.

    Without a file the defaults are loopback-only: multicast scouting and gossip off,
    a client waits up to `connect_timeout_ms` for its router and retries (50 ms
    doubling to 1 s), and reconnects by itself if the router restarts. `mode` None
    means "client" when only `connect` is given, else "peer"; the router process
    passes mode="router". `lease_ms` lowers how long a hung (not killed) peer keeps
    its liveliness token (Zenoh's default is 10 s).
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
        cfg.insert_json5("scouting/gossip/enabled", "false")
        cfg.insert_json5("connect/timeout_ms", json.dumps({"router": -1, "peer": -1, "client": connect_timeout_ms}))
        cfg.insert_json5(
            "connect/retry",
            json.dumps({"period_init_ms": 50, "period_max_ms": 1000, "period_increase_factor": 2}),
        )
    connect = _env_list(ENV_CONNECT) or connect
    listen = _env_list(ENV_LISTEN) or listen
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
    if lease_ms is not None:
        cfg.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
    return cfg


