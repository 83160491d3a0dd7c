"""python -m services.simulator [options]

    --model double_integrator | unicycle   --height 0.5 (unicycle sensing height)
    --position=x,y,z --heading RAD | --x0=x1,...,xn      initial state (use '=' before negative numbers)
    --rate-hz 50 (dt = 1/rate)  --no-realtime (run as fast as possible)  --max-ticks N
    --scene NAME | --ply PATH (+ --scene-seed --scale --rotation --translation --min-opacity,
                                 as the map store) ground truth for contact; none: no checks
    --r-v 0.15 (robot ball radius) --k-sigma 1.0 --command-max-age 0.2 --a-max A --u-max-accel U --rest-speed 1e-3
    --obs-hz 0 (ground-truth RGB+depth observations on sim.observation; 0: off)
    --state-file PATH --state-max-age 120 --v-max 0.5 (resume from PATH if it is recent and possible)
    --monitor-hz 20 (states also on sim/state_slow, the off-loop services' stream; 0: off)
    --robot r0 --prefix splatpilot --connect tcp/127.0.0.1:7447 [--zenoh-config FILE]
"""

from __future__ import annotations

import argparse

from services.common import add_map_source_args, add_node_args, config_from_args, floats, map_source_from_args, run
from services.simulator.config import SimulatorConfig
from services.simulator.service import main
from shared.params import Params
from shared.wire.node import MONITOR_HZ

_P = Params()


def parse_args(argv: list[str] | None = None) -> SimulatorConfig:
    ap = argparse.ArgumentParser(prog="python -m services.simulator", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    add_node_args(ap, prefix=True, zenoh_config=True, model="double_integrator", height=0.5)
    ap.add_argument("--position", type=floats, default=(0.0, 0.0, 0.5))
    ap.add_argument("--heading", type=float, default=0.0)
    ap.add_argument("--x0", type=floats, default=None)
    ap.add_argument("--rate-hz", type=float, default=_P.control_hz)
    ap.add_argument("--no-realtime", action="store_true")
    ap.add_argument("--max-ticks", type=int, default=None)
    ap.add_argument("--obs-hz", type=float, default=0.0)
    add_map_source_args(ap, required=False)  # ground truth is optional here
    ap.add_argument("--r-v", type=float, default=_P.r_v)
    ap.add_argument("--k-sigma", type=float, default=1.0)
    ap.add_argument("--command-max-age", type=float, default=_P.command_max_age_s)
    ap.add_argument("--a-max", type=float, default=_P.a_max)
    ap.add_argument("--u-max-accel", type=float, default=_P.u_max_accel)
    ap.add_argument("--rest-speed", type=float, default=1e-3)
    ap.add_argument("--monitor-hz", type=float, default=MONITOR_HZ,
                    help="copy states to sim/state_slow this often (the off-loop services' stream; 0: none)")
    ap.add_argument("--state-file", default=None, help="save the last published state here; resume from it at start")
    ap.add_argument("--state-max-age", type=float, default=120.0,
                    help="a state file written longer ago than this [s] is not resumed (nor one from the future)")
    ap.add_argument("--v-max", type=float, default=_P.v_max,
                    help="the nominal's speed clip [m/s]: a state file much faster than it is resumed at rest")
    a = ap.parse_args(argv)
    try:
        source = map_source_from_args(a) if (a.scene or a.ply) else None
        return config_from_args(SimulatorConfig, a, map=source, command_max_age_s=a.command_max_age,
                                realtime=not a.no_realtime, state_max_age_s=a.state_max_age)
    except ValueError as e:
        ap.error(str(e))


if __name__ == "__main__":
    run(main, parse_args)
