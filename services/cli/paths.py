"""Where the CLI finds things on disk: the checkout, the default graph, the log dirs of
`splatpilot up` and `splatpilot demo`, and the name of the `up` state file."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]  # the checkout: deploy/, benchmarks/ and the graph live here
DEFAULT_GRAPH = ROOT / "deploy" / "graph.toml"
DEFAULT_LOG_DIR = Path("runs/up")
STATE_NAME = "up.json"
DEMO_LOG_DIR = Path("runs/demo/logs")  # `splatpilot demo --out runs/demo` runs its graph with --log-dir <out>/logs
