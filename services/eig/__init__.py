"""The perception (EIG) service (logic in services/eig/service.py)."""
