"""The local Zenoh router service (logic in services/router/service.py)."""
