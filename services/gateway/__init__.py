"""The HTTP/WebSocket gateway service (state in services/gateway/service.py, routes in routes_*.py)."""
