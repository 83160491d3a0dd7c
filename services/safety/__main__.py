from __future__ import annotations

import argparse

from services.common import add_node_args, config_from_args, run
from services.safety.service import SafetyConfig, main


def parse_args(argv: list[str] | None = None) -> SafetyConfig:
    ap = argparse.ArgumentParser(prog="python -m services.safety", description="splatpilot safety-risk service")
    add_node_args(ap, model="double_integrator", height=0.5)
    ap.add_argument("--map-timeout", type=float, default=60.0)
    a = ap.parse_args(argv)
    return config_from_args(SafetyConfig, a, map_timeout_s=a.map_timeout)


if __name__ == "__main__":
    run(main, parse_args)
