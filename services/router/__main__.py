from __future__ import annotations

import argparse
import logging
import sys

from services.router import RouterConfig, main


def parse_args(argv: list[str] | None = None) -> RouterConfig:
    ap = argparse.ArgumentParser(prog="python -m services.router", description=__doc__)
    ap.add_argument("--listen", default="tcp/127.0.0.1:7447", help="comma-separated Zenoh endpoints")
    ap.add_argument("--robot", default="r0")
    ap.add_argument("--prefix", default="splatpilot")
    ap.add_argument("--zenoh-config", default=None, help="json5 router config (e.g. deploy/zenoh-router.json5)")
    a = ap.parse_args(argv)
    return RouterConfig(
        listen=[e.strip() for e in a.listen.split(",") if e.strip()],
        robot=a.robot,
        prefix=a.prefix,
        zenoh_config_file=a.zenoh_config,
    )


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    sys.exit(main(parse_args()))
