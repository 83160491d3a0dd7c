"""python -m services.fleet_safety --robots r0,r1 [--site site] [--prefix splatpilot] [--model drone]
    [--rate-hz 50] [--t-free 0.25] [--connect tcp/127.0.0.1:7447]"""

from __future__ import annotations

import argparse

from services.common import config_from_args, run
from services.fleet_safety.service import FleetSafetyConfig, main
from shared.safety.dynamics import FLEET_MODELS


def parse_args(argv: list[str] | None = None) -> FleetSafetyConfig:
    ap = argparse.ArgumentParser(prog="python -m services.fleet_safety", description=__doc__)
    ap.add_argument("--connect", default="tcp/127.0.0.1:7447")
    ap.add_argument("--robots", required=True, help="comma-separated robot ids")
    ap.add_argument("--site", default="site")
    ap.add_argument("--prefix", default="splatpilot")
    ap.add_argument("--model", default="drone", choices=FLEET_MODELS)
    ap.add_argument("--rate-hz", type=float, default=50.0)
    ap.add_argument("--t-free", type=float, default=0.25)
    a = ap.parse_args(argv)
    try:
        return config_from_args(FleetSafetyConfig, a, robots=tuple(r.strip() for r in a.robots.split(",") if r.strip()),
                                t_free_s=a.t_free)
    except ValueError as e:
        ap.error(str(e))


if __name__ == "__main__":
    run(main, parse_args)
