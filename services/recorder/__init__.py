"""The rerun recorder service: the transport and main in service.py, what is logged (entities,
the writer) in entities.py, the files (recording, blueprint, segments) in segments.py, the
configuration in config.py, the live web viewer in web_viewer.py."""
