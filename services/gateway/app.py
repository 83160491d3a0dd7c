"""The gateway's FastAPI app and entry point: `create_app` builds the app from the routers of
routes_goals, routes_params, routes_status, routes_web and routes_fleet around one `Gateway`
(services/gateway/state.py), and `main` serves it with uvicorn until SIGINT/SIGTERM.

Glue only. HTTP requests become Zenoh messages (shared.wire); Zenoh messages become HTTP
answers and WebSocket records. Imports the routes; nothing in the gateway imports this module
but its __main__.

Endpoints (mutating ones need `Authorization: Bearer <token>`):
    POST   /goals            {"position": [x, y, z], "heading"?: rad, "tolerance"?: m}
    GET    /goals, /goals/{id}
    DELETE /goals/{id}
    GET    /params           PATCH /params   {name: value, ...} (all or nothing)
    POST   /sim/{op}         op in reset | pause | resume
    GET    /health, /map     /health: liveliness, and each service's heartbeat (health/<name>: its
                             age, counters, gauges, a stall flag; see Gateway.heartbeats)
    GET    /recorder         the recorder's status, with its rerun live view URL (web_url) when served
    GET    /map/points?max=20000   a subsample of the map's splats for plotting (see map_points)
    GET    /                 the operator dashboard (static files in services/gateway/static/)
    WS     /telemetry        JSON records {"topic": ..., "body": ...}; topics ctrl.telemetry,
                             ctrl.goal_status, sim.state (decimated), map.version, eig.directions
                             (small fields only: arrays over 64 values are left out)
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import secrets
import signal
from collections.abc import AsyncIterator
from typing import Any

import uvicorn
from fastapi import FastAPI
from fastapi.exceptions import RequestValidationError
from fastapi.staticfiles import StaticFiles

from services.common import ConfigError
from services.gateway import routes_fleet, routes_goals, routes_params, routes_status, routes_web
from services.gateway.deps import on_validation_error
from services.gateway.guards import checked_limiter, on_method_not_allowed
from services.gateway.openapi import gateway_openapi
from services.gateway.state import Gateway, GatewayConfig

log = logging.getLogger("splatpilot.gateway")


def resolve_token(config: GatewayConfig) -> tuple[str, bool]:
    """(token, generated): the config's, else $SPLATPILOT_TOKEN, else a new random one."""
    token = config.token or os.environ.get("SPLATPILOT_TOKEN")
    if token:
        return token, False
    return secrets.token_urlsafe(24), True


def create_app(config: GatewayConfig, token: str) -> FastAPI:
    """The FastAPI app: the Gateway state (app.state.gateway) and the routers of
    routes_goals, routes_params, routes_status and routes_web. Its lifespan opens the Zenoh
    session; the caller announces liveliness (`app.state.gateway.node.announce()`) once the
    server listens (main() does)."""
    limiter = checked_limiter(config)  # (ValueError: a bad setting)
    gw = Gateway(config)

    async def republish() -> None:
        period = 1.0 / config.params_publish_hz
        while True:
            await asyncio.sleep(period)  # a rate, not a wait for a peer
            try:
                gw.publish_params()
            except Exception:
                log.exception("gateway: params re-publish failed")

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        await asyncio.to_thread(gw.start, asyncio.get_running_loop())
        task = asyncio.create_task(republish())
        try:
            yield
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
            await asyncio.to_thread(gw.stop)

    app = FastAPI(title="splatpilot gateway", version="1", lifespan=lifespan,
                  description="Goals, parameters, health and telemetry of one splatpilot robot.")
    app.state.gateway = gw
    app.state.token = token
    app.state.params_limiter = limiter
    app.add_exception_handler(RequestValidationError, on_validation_error)
    app.add_exception_handler(405, on_method_not_allowed)  # Allow: every method of the path
    app.openapi = lambda: gateway_openapi(app)  # type: ignore[method-assign]  # the error bodies it sends
    for module in (routes_goals, routes_params, routes_status, routes_web, routes_fleet):
        app.include_router(module.router)
    if routes_web.STATIC_DIR.is_dir():
        app.mount("/static", StaticFiles(directory=routes_web.STATIC_DIR), name="static")
    return app


def main(config: GatewayConfig) -> int:
    """Run the gateway until SIGINT/SIGTERM."""
    token, generated = resolve_token(config)
    if generated:
        print(f"gateway: no token configured; generated token: {token}", flush=True)
    try:
        app = create_app(config, token)
    except ValueError as e:  # an invalid params file or setting: exit EXIT_CONFIG (never restarted), not 1
        raise ConfigError(str(e)) from e

    class Server(uvicorn.Server):
        async def startup(self, sockets: Any = None) -> None:
            await super().startup(sockets)
            if not self.started:
                return
            port = config.port
            with contextlib.suppress(Exception):
                port = self.servers[0].sockets[0].getsockname()[1]
            app.state.gateway.node.announce()  # alive once HTTP is served
            print(f"gateway: listening on http://{config.host}:{port}", flush=True)

    server = Server(uvicorn.Config(app, host=config.host, port=config.port, log_level=config.log_level,
                                   lifespan="on"))
    # uvicorn handles SIGINT/SIGTERM (graceful shutdown) and then re-raises the signal to the
    # handler that was installed before it: a no-op here, so a requested stop exits 0.
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: None)
    server.run()
    return 0 if server.started else 1
