"""The simulator service (logic in services/simulator/service.py)."""
