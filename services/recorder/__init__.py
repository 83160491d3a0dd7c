"""The rerun recorder service (logic in services/recorder/service.py, web viewer in web_viewer.py)."""
