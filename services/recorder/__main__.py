from __future__ import annotations

import argparse
import logging
import sys

from services.recorder import COLOR_MODES, RecorderConfig, main


def parse_args(argv: list[str] | None = None) -> RecorderConfig:
    ap = argparse.ArgumentParser(prog="python -m services.recorder",
                                 description="splatpilot recorder: one rerun .rrd per run from the wire")
    ap.add_argument("--out", required=True, help="path of the .rrd file")
    ap.add_argument("--connect", default="tcp/127.0.0.1:7447", help="comma-separated Zenoh router endpoints")
    ap.add_argument("--robot", default="r0")
    ap.add_argument("--prefix", default="splatpilot")
    ap.add_argument("--max-splats", type=int, default=100_000, help="splats logged per map version")
    ap.add_argument("--color-by", default="auto", choices=COLOR_MODES)
    ap.add_argument("--traj-step", type=float, default=0.02, help="a trajectory point every this much motion [m]")
    ap.add_argument("--map-timeout", type=float, default=30.0)
    ap.add_argument("--zenoh-config", default=None)
    a = ap.parse_args(argv)
    try:
        return RecorderConfig(out=a.out, connect=[e for e in a.connect.split(",") if e], robot=a.robot,
                              prefix=a.prefix, max_splats=a.max_splats, color_by=a.color_by,
                              traj_step_m=a.traj_step, map_timeout_s=a.map_timeout,
                              zenoh_config_file=a.zenoh_config)
    except ValueError as e:
        ap.error(str(e))


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    sys.exit(main(parse_args()))
