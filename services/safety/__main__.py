from __future__ import annotations

import argparse
import logging
import sys

from services.safety import SafetyConfig, main


def parse_args(argv: list[str] | None = None) -> SafetyConfig:
    ap = argparse.ArgumentParser(prog="python -m services.safety", description="splatpilot safety-risk service")
    ap.add_argument("--connect", default="tcp/127.0.0.1:7447", help="comma-separated Zenoh router endpoints")
    ap.add_argument("--robot", default="r0")
    ap.add_argument("--model", default="double_integrator", choices=["double_integrator", "unicycle"])
    ap.add_argument("--height", type=float, default=0.5, help="unicycle sensing height [m]")
    ap.add_argument("--map-timeout", type=float, default=60.0)
    a = ap.parse_args(argv)
    return SafetyConfig(connect=[e for e in a.connect.split(",") if e], robot=a.robot, model=a.model,
                        height=a.height, map_timeout_s=a.map_timeout)


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    sys.exit(main(parse_args()))
