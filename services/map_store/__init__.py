"""The map store service (see services/map_store/service.py)."""

from services.map_store.service import UPDATE_OPS, MapStore, MapStoreConfig, main

__all__ = ["UPDATE_OPS", "MapStore", "MapStoreConfig", "main"]
