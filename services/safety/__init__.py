"""The safety-risk service (logic in services/safety/service.py)."""
