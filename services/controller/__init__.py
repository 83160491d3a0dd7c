"""The QP controller service (logic in services/controller/service.py)."""
