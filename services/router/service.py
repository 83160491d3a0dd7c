"""The local Zenoh router: every splatpilot service connects to it in client mode.

    python -m services.router --listen tcp/127.0.0.1:7447 [--robot r0] [--zenoh-config FILE]

It runs the Zenoh Python package in mode "router" (no zenohd is needed) and declares
the liveliness token `<prefix>/<robot>/alive/router`. SIGINT/SIGTERM close it.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field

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


def main(config: RouterConfig, stop: threading.Event | None = None) -> int:
    """Run the router until `stop` is set (or SIGINT/SIGTERM when run as the main thread)."""
    stop = stop_on_signals(stop)
    cfg = zenoh_config(listen=config.listen, mode="router", config_file=config.zenoh_config_file)
    with ServiceNode("router", Keys(config.robot, config.prefix), cfg, announce=True):
        print(f"router: listening on {','.join(config.listen)}", flush=True)
        stop.wait()
    log.info("router: closed")
    return 0
