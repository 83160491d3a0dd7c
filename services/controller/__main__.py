from __future__ import annotations

import argparse

from services.common import add_node_args, config_from_args, run
from services.controller.service import ControllerConfig, main
from shared.wire.node import MONITOR_HZ


def parse_args(argv: list[str] | None = None) -> ControllerConfig:
    ap = argparse.ArgumentParser(prog="python -m services.controller", description="splatpilot QP controller")
    add_node_args(ap, model="double_integrator", height=0.5)
    ap.add_argument("--stall-s", type=float, default=30.0, help="abort a goal with no progress for this long")
    ap.add_argument("--state-dir", default=None, help="persist the current goal here (goal.json); resumed on restart")
    ap.add_argument("--planner", choices=("required", "optional"), default="optional",
                    help="required: a goal the planner does not answer is aborted; optional: flown straight "
                         "(the filter the only guard; for graphs without a planner)")
    ap.add_argument("--plan-timeout", type=float, default=25.0, help="how long a goal waits for its first route [s]")
    ap.add_argument("--site", default=None,
                    help="a fleet's site: the shield's map is the site's (<prefix>/<site>/map/*)")
    ap.add_argument("--monitor-hz", type=float, default=MONITOR_HZ,
                    help="copy telemetry to ctrl/telemetry_slow this often (the gateway's stream; 0: none)")
    a = ap.parse_args(argv)
    if not a.monitor_hz >= 0:
        ap.error(f"--monitor-hz: expected a number >= 0, got {a.monitor_hz}")
    return config_from_args(ControllerConfig, a, plan_timeout_s=a.plan_timeout)


if __name__ == "__main__":
    run(main, parse_args)
