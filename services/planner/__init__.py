"""The planner service: routes through the risk field for the controller (see service.py)."""
