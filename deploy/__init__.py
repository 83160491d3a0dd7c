"""Deployment: the process graph (graph.toml), its supervisor, Zenoh configs."""
