"""The map store service (logic in services/map_store/service.py, validation.py, persistence.py)."""
