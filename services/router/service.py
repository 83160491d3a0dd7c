"""The local Zenoh router: every splatpilot service connects to it in client mode.

    python -m services.router --listen tcp/127.0.0.1:7447 [--robot r0] [--zenoh-config FILE] [--auth-dir DIR]

It runs the Zenoh Python package in mode "router" (no zenohd is needed) and declares
the liveliness token `<prefix>/<robot>/alive/router`. SIGINT/SIGTERM close it.

With `--auth-dir DIR` (written by shared.wire.acl.write_auth_dir; the supervisor makes one
per run) every session must authenticate with a user/password of DIR/users.txt (Zenoh
transport.auth.usrpwd), and, when DIR/acl.json exists, the router enforces that generated
access_control (default deny). Without it the bus is open (tests and local experiments only).
"""

from __future__ import annotations

import json
import logging
import threading
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode, stop_on_signals

log = logging.getLogger("splatpilot.router")


@dataclass(frozen=True)
class RouterConfig:
    listen: list[str] = field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    robot: str = "r0"
    prefix: str = "splatpilot"
    zenoh_config_file: str | None = None
    auth_dir: str | None = None


def add_router_auth(cfg: zenoh.Config, auth_dir: str | Path) -> bool:
    """Require usrpwd authentication (DIR/users.txt, the router's own entry from
    DIR/credentials.json) and, if DIR/acl.json exists, enforce it. Returns whether ACL is on."""
    d = Path(auth_dir)
    creds = json.loads((d / "credentials.json").read_text())
    cfg.insert_json5("transport/auth/usrpwd", json.dumps({
        "user": "router", "password": creds["users"]["router"], "dictionary_file": str((d / "users.txt").resolve()),
    }))
    acl = d / "acl.json"
    if acl.exists():
        cfg.insert_json5("access_control", acl.read_text())
        return True
    return False


def main(config: RouterConfig, stop: threading.Event | None = None) -> int:
    """Run the router until `stop` is set (or SIGINT/SIGTERM when run as the main thread)."""
    stop = stop_on_signals(stop)
    cfg = zenoh_config(listen=config.listen, mode="router", config_file=config.zenoh_config_file)
    auth = "open (no authentication)"
    if config.auth_dir:
        acl = add_router_auth(cfg, config.auth_dir)
        auth = "usrpwd authentication" + (", access control (default deny)" if acl else "")
    with ServiceNode("router", Keys(config.robot, config.prefix), cfg, announce=True):
        print(f"router: listening on {','.join(config.listen)} ({auth})", flush=True)
        stop.wait()
    log.info("router: closed")
    return 0
