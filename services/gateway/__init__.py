"""The HTTP/WebSocket gateway service (see services/gateway/app.py)."""

from services.gateway.app import GatewayConfig, create_app, main

__all__ = ["GatewayConfig", "create_app", "main"]
