"""The HTTP/WebSocket gateway service (state in state.py, disk stores in stores.py,
routes in routes_*.py, the app and main in app.py)."""
