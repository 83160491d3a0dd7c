from __future__ import annotations

import argparse

from services.common import add_node_args, config_from_args, run
from services.planner.service import PlannerConfig, main


def parse_args(argv: list[str] | None = None) -> PlannerConfig:
    ap = argparse.ArgumentParser(prog="python -m services.planner", description="splatpilot route planner")
    add_node_args(ap, model="double_integrator", height=0.5)
    ap.add_argument("--map-timeout", type=float, default=60.0)
    ap.add_argument("--robots", default="", help="comma-separated robot ids: one site planner for all of them")
    ap.add_argument("--site", default="site", help="with --robots: the site whose map they share")
    ap.add_argument("--prefix", default="splatpilot")
    ap.add_argument("--lazy-grid", action="store_true",
                    help="evaluate the risk field only where the search goes (no whole-grid build)")
    # (python -m services.planner.looking: look-then-pass on; services/planner/looks.py)
    ap.add_argument("--look-hold", type=float, default=4.0, help="the longest hold at a viewpoint [s]")
    ap.add_argument("--look-view-period", type=float, default=0.05,
                    help="a view's cost at the viewpoint in the decision [s] (the real hold is longer: obs_hz)")
    ap.add_argument("--look-max-looks", type=int, default=10, help="the most views a look may count on")
    a = ap.parse_args(argv)
    robots = tuple(r.strip() for r in a.robots.split(",") if r.strip())
    return config_from_args(PlannerConfig, a, map_timeout_s=a.map_timeout, robots=robots,
                            site=a.site if robots else None, look_hold_s=a.look_hold,
                            look_view_period_s=a.look_view_period, look_max_looks=a.look_max_looks)


if __name__ == "__main__":
    run(main, parse_args)
