"""`splatpilot`: one command line for the whole system.

    splatpilot demo [--scene stonehenge] [--in-process]   the main job (see README)
    splatpilot up [--scene S] [--port P] [--detach]       start the service graph; prints URL and token
        (demo, up: --ply FILE [--scale S] [--translate X,Y,Z] instead of --scene: your own map)
    splatpilot down                                       stop a graph started with `up --detach`
    splatpilot goal X Y Z [--tolerance T] [--wait]        send a goal to a running gateway
    splatpilot goal X Y Z --robot r1 [--wait]            ... to one robot of a fleet (POST /robots/r1/goals)
    splatpilot cancel [GOAL_ID]                           cancel a goal (default: the newest active)
    splatpilot params [NAME=VALUE ...]                    show or change parameters
    splatpilot status                                     health of a running graph
    splatpilot record                                     where the rerun recording (.rrd) is
    splatpilot bench NAME [ARGS ...]                      python -m benchmarks.NAME ARGS
    splatpilot scene inspect FILE.ply | scene generate NAME OUT.ply
    splatpilot navigate (--scene S | --ply F [--scale S] [--translate X,Y,Z]) --start X,Y,Z --goal X,Y,Z
                                                          plan + track + filter in-process (no services)

The gateway URL and token: --url/--token, else $SPLATPILOT_URL/$SPLATPILOT_TOKEN, else
the state file of `splatpilot up` (--state, $SPLATPILOT_STATE, ./runs/up/up.json).
See docs/guide/operator.md.

Exit codes: 0 ok, 1 the run failed (collision, goal not reached, gateway unreachable,
a service down), 2 bad usage or input (bad parameter value, bad token).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import NoReturn

from services.cli import operator as op
from services.cli.client import CliError, resolve_target
from services.cli.demo import demo_in_process, run_demo
from services.cli.navigate import add_arguments as navigate_arguments
from services.cli.navigate import run as run_navigate
from services.cli.paths import DEFAULT_GRAPH
from services.cli.recording import cmd_record
from services.cli.scene_args import add_map_args, join_negative_coords, map_problem, xyz
from services.cli.scene_cmd import scene_generate, scene_inspect


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line usage error: `splatpilot goal: error: ... (see `splatpilot goal --help`)`
    on stderr and exit status 2 (the subcommands' parsers are of this class too)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see `{self.prog} --help`)\n")


def main(argv: list[str] | None = None) -> int:
    ap = _Parser(prog="splatpilot", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True, metavar="COMMAND")
    d = sub.add_parser("demo", help="the main job: a goal on a built-in scene, with a recording and a summary")
    d.add_argument("--in-process", action="store_true", help="run the library loop without the services")
    d.add_argument("--out", default="runs/demo")
    d.add_argument("--seed", type=int, default=0)
    add_map_args(d, "stonehenge")
    s = sub.add_parser("scene", help="generate, convert or inspect scenes")
    s_sub = s.add_subparsers(dest="scene_cmd", required=True, metavar="inspect|generate")
    si = s_sub.add_parser("inspect")
    si.add_argument("path")
    si.add_argument("--scale", type=float, default=1.0, help="inspect the map as loaded with this scale")
    si.add_argument("--translate", type=xyz, default=None, metavar="X,Y,Z", help="... and this translation [m]")
    sg = s_sub.add_parser("generate")
    sg.add_argument("name")
    sg.add_argument("out")
    sg.add_argument("--seed", type=int, default=0)

    def target_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("--url", help="gateway URL (default $SPLATPILOT_URL, else the `up` state file)")
        p.add_argument("--token", help="gateway token (default $SPLATPILOT_TOKEN, else the `up` state file)")
        p.add_argument("--state", help="state file of `splatpilot up` (default $SPLATPILOT_STATE or runs/up/up.json)")

    u = sub.add_parser("up", help="start the service graph through the supervisor; print the gateway URL and token")
    u.add_argument("--graph", default=str(DEFAULT_GRAPH))
    u.add_argument("--log-dir", default="runs/up", help="logs, recording and the state file (up.json) go here")
    u.add_argument("--port", type=int, default=8080, help="gateway port (0: a free one)")
    add_map_args(u, None)
    u.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="override a graph var (repeatable), e.g. --set start=-1,0,0.6")
    u.add_argument("--token", default=None, help="gateway token (default $SPLATPILOT_TOKEN, else a new random one)")
    u.add_argument("--detach", action="store_true", help="leave the graph running in the background and return")
    u.add_argument("--timeout", type=float, default=180.0, help="seconds to wait for every service")
    dn = sub.add_parser("down", help="stop the graph started by `splatpilot up --detach`")
    dn.add_argument("--state", help="state file (default $SPLATPILOT_STATE or runs/up/up.json)")
    g = sub.add_parser("goal", help="send a goal to the running gateway")
    for axis in ("x", "y", "z"):  # three positionals: argparse cannot format a tuple metavar (help, usage errors)
        g.add_argument(axis, type=float, metavar=axis.upper(), help=f"goal {axis} [m]")
    g.add_argument("--tolerance", type=float, default=0.2, help="m (default 0.2)")
    g.add_argument("--heading", type=float, default=None, help="rad (unicycle)")
    g.add_argument("--wait", action="store_true", help="show progress until the goal is reached or aborted")
    g.add_argument("--timeout", type=float, default=300.0, help="--wait gives up after this many seconds")
    g.add_argument("--robot", default=None, help="a fleet's robot id (the gateway's /robots/{id}/goals)")
    target_args(g)
    c = sub.add_parser("cancel", help="cancel a goal (default: the newest active one)")
    c.add_argument("goal_id", nargs="?")
    target_args(c)
    pa = sub.add_parser("params", help="show the parameters, or change some: NAME=VALUE ... (all or nothing)")
    pa.add_argument("assignments", nargs="*", metavar="NAME=VALUE")
    target_args(pa)
    st = sub.add_parser("status", help="health of every service of the running graph")
    st.add_argument("--json", action="store_true", help="print the gateway's /health body")
    target_args(st)
    r = sub.add_parser("record", help="where the rerun recording of the running (or last) graph is")
    r.add_argument("--state", help="state file (default $SPLATPILOT_STATE or runs/up/up.json)")
    nv = sub.add_parser("navigate", help="plan, track and filter in-process on a scene or a PLY (no services)")
    navigate_arguments(nv)
    b = sub.add_parser("bench", help="run a benchmark: python -m benchmarks.NAME [ARGS ...]")
    b.add_argument("name", nargs="?", help="a module of benchmarks/ (omit it for the list)")
    b.add_argument("args", nargs=argparse.REMAINDER, help="passed on to the benchmark")
    try:
        a = ap.parse_args(join_negative_coords(sys.argv[1:] if argv is None else list(argv)))
    except SystemExit as e:  # --help (0) or a usage error (2, one line on stderr)
        return e.code if isinstance(e.code, int) else 2
    if a.cmd in ("up", "demo") and (problem := map_problem(a)):
        print(f"splatpilot {a.cmd}: error: {problem} (see `splatpilot {a.cmd} --help`)", file=sys.stderr)
        return 2
    try:
        if a.cmd == "up":
            return op.cmd_up(a.graph, a.log_dir, a.port, a.scene, a.sets, a.token, a.detach, a.timeout,
                             ply=a.ply, scale=a.scale, translate=a.translate)
        if a.cmd == "down":
            return op.cmd_down(a.state)
        if a.cmd == "record":
            return cmd_record(a.state)
        if a.cmd == "bench":
            return op.cmd_bench(a.name, a.args)
        if a.cmd in ("goal", "cancel", "params", "status"):
            t = resolve_target(a.url, a.token, a.state)
            if a.cmd == "goal" and a.robot is not None:
                return op.robot_goal(t, a.robot, [a.x, a.y, a.z], a.tolerance, a.heading, a.wait, a.timeout)
            if a.cmd == "goal":
                return op.cmd_goal(t, [a.x, a.y, a.z], a.tolerance, a.heading, a.wait, a.timeout)
            if a.cmd == "cancel":
                return op.cmd_cancel(t, a.goal_id)
            if a.cmd == "params":
                return op.cmd_params(t, a.assignments)
            return op.cmd_status(t, a.json)
    except CliError as e:
        print(f"splatpilot {a.cmd}: {e}", file=sys.stderr)
        return e.code
    except KeyboardInterrupt:
        return 1
    try:
        if a.cmd == "navigate":
            return run_navigate(a)
        if a.cmd == "demo":
            if a.in_process:
                return demo_in_process(a.scene, Path(a.out), seed=a.seed, ply=a.ply, scale=a.scale,
                                       translate=a.translate)
            return run_demo(a.scene, Path(a.out), seed=a.seed, ply=a.ply, scale=a.scale, translate=a.translate)
        if a.cmd == "scene" and a.scene_cmd == "inspect":
            return scene_inspect(a.path, a.scale, a.translate)
        if a.cmd == "scene" and a.scene_cmd == "generate":
            return scene_generate(a.name, a.out, a.seed)
    except (ValueError, FileNotFoundError) as e:
        print(f"splatpilot: {e}", file=sys.stderr)
        return 2
    return 2


if __name__ == "__main__":
    sys.exit(main())

