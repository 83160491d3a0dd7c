"""python -m services.gateway --port 8080 --zenoh-connect tcp/127.0.0.1:7447 --robot r0 [--token T]"""

from __future__ import annotations

import argparse

from services.common import config_from_args, endpoints, run
from services.gateway.app import main
from services.gateway.state import GatewayConfig


def parse_args(argv: list[str] | None = None) -> GatewayConfig:
    ap = argparse.ArgumentParser(prog="python -m services.gateway", description=__doc__)
    ap.add_argument("--host", default="127.0.0.1", help="bind address (default loopback)")
    ap.add_argument("--port", type=int, default=8080, help="0: any free port")
    ap.add_argument("--robot", default="r0")
    ap.add_argument("--prefix", default="splatpilot")
    ap.add_argument("--zenoh-connect", default=None, help="comma-separated endpoints, e.g. tcp/127.0.0.1:7447")
    ap.add_argument("--zenoh-listen", default=None)
    ap.add_argument("--zenoh-mode", default=None, choices=("peer", "client"))
    ap.add_argument("--zenoh-config", default=None, help="json5 Zenoh config file")
    ap.add_argument("--token", default=None, help="bearer token (default $SPLATPILOT_TOKEN, else generated)")
    ap.add_argument("--params-file", default=None, help="persist accepted parameters here (JSON)")
    ap.add_argument("--goals-file", default=None, help="persist the goal table here (JSON, atomic)")
    ap.add_argument("--request-timeout", type=float, default=1.0, help="Zenoh get timeout, s")
    ap.add_argument("--goal-timeout", type=float, default=30.0,
                    help="how long POST /goals waits for the controller (it answers once the planner has a route), s")
    ap.add_argument("--sim-state-hz", type=float, default=10.0, help="sim state rate on /telemetry")
    ap.add_argument("--log-level", default="info")
    ap.add_argument("--robots", default="", help="a fleet: comma-separated robot ids served at /robots/{id}/...")
    ap.add_argument("--params-rate", type=float, default=1.0,
                    help="PATCH /params: accepted changes per second and client after the burst (then 429)")
    ap.add_argument("--params-burst", type=int, default=10, help="PATCH /params: changes a client may make at once")
    ap.add_argument("--goal-margin", type=float, default=2.0,
                    help="POST /goals: how far outside the map's splat centres a goal may lie, m (else 422)")
    ap.add_argument("--allow-origin", action="append", default=[], metavar="ORIGIN",
                    help="a WebSocket Origin allowed besides the gateway's own, e.g. https://ops.example:443 "
                         "(repeatable; '*': any)")
    a = ap.parse_args(argv)
    return config_from_args(
        GatewayConfig, a,
        zenoh_connect=endpoints(a.zenoh_connect) or None, zenoh_listen=endpoints(a.zenoh_listen) or None,
        request_timeout_s=a.request_timeout, goal_timeout_s=a.goal_timeout, sim_state_ws_hz=a.sim_state_hz,
        robots=tuple(r.strip() for r in a.robots.split(",") if r.strip()),
        params_rate_hz=a.params_rate, params_burst=a.params_burst, goal_margin_m=a.goal_margin,
        allow_origins=tuple(a.allow_origin),
    )


if __name__ == "__main__":
    run(main, parse_args)
