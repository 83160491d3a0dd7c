"""Where the CLI finds things on disk: the checkout, the default graph, the log dirs of
`splatpilot up` and `splatpilot demo`, and the name of the `up` state file."""

from __future__ import annotations

from pathlib import Path

# where the packages deploy/, services/ and shared/ are: the checkout, or site-packages when installed
# from the wheel (deploy/graph.toml and the Zenoh configs are package data; benchmarks/ is the checkout's)
ROOT = Path(__file__).resolve().parents[2]
DEFAULT_GRAPH = ROOT / "deploy" / "graph.toml"
DEFAULT_LOG_DIR = Path("runs/up")
STATE_NAME = "up.json"
DEMO_LOG_DIR = Path("runs/demo/logs")  # `splatpilot demo --out runs/demo` runs its graph with --log-dir <out>/logs
