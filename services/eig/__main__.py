from __future__ import annotations

import argparse

from services.common import add_node_args, config_from_args, run
from services.eig.service import BACKENDS, EigConfig, main


def parse_args(argv: list[str] | None = None) -> EigConfig:
    d = EigConfig()
    ap = argparse.ArgumentParser(prog="python -m services.eig",
                                 description="splatpilot perception service: risk-aware EIG directions")
    add_node_args(ap, robot=d.robot, model=d.model, model_help="double_integrator: idle (no heading, no perception)",
                  height=d.height)
    ap.add_argument("--backend", default=d.backend, choices=list(BACKENDS))
    ap.add_argument("--width", type=int, default=d.width, help="rendered view width [px]")
    ap.add_argument("--image-height", type=int, default=d.image_height, help="rendered view height [px]")
    ap.add_argument("--fov-x-deg", type=float, default=d.fov_x_deg)
    ap.add_argument("--far", type=float, default=d.far, help="render range [m]")
    ap.add_argument("--n-waypoints", type=int, default=d.n_waypoints)
    ap.add_argument("--horizon", type=float, default=d.horizon_m, help="path to the goal cut at this length [m]")
    ap.add_argument("--lookahead", type=float, default=d.lookahead_m, help="path ahead without a goal [m]")
    ap.add_argument("--prior-move", type=float, default=d.prior_move_m, help="add a prior view after moving [m]")
    ap.add_argument("--prior-turn", type=float, default=d.prior_turn_rad, help="... or turning [rad]")
    ap.add_argument("--nbv-every", type=int, default=d.nbv_every, help="next-best view every N updates (0: off)")
    ap.add_argument("--map-timeout", type=float, default=d.map_timeout_s)
    ap.add_argument("--predict", action="store_true",
                    help="answer eig/predict also with a model without heading (loads the map for it)")
    a = ap.parse_args(argv)
    return config_from_args(EigConfig, a, horizon_m=a.horizon, lookahead_m=a.lookahead, prior_move_m=a.prior_move,
                            prior_turn_rad=a.prior_turn, map_timeout_s=a.map_timeout)


if __name__ == "__main__":
    run(main, parse_args)
