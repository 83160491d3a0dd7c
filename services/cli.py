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
See docs/operator.md.

Exit codes: 0 ok, 1 the run failed (collision, goal not reached, gateway unreachable,
a service down), 2 bad usage or input (bad parameter value, bad token).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any, NoReturn

import numpy as np


def _progress(label: str, frac: float, extra: str = "") -> None:
    n = 30
    k = int(round(max(0.0, min(1.0, frac)) * n))
    sys.stderr.write(f"\r{label} [{'#' * k}{'.' * (n - k)}] {100 * frac:5.1f}% {extra}   ")
    sys.stderr.flush()


def _git_commit() -> str:
    import subprocess
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).resolve().parents[1], timeout=5).stdout.strip() or "unknown"
    except Exception:
        return "unknown"


def demo_in_process(scene_name: str, out_dir: Path, seed: int = 0, duration_s: float = 60.0, ply: str | None = None,
                    scale: float = 1.0, translate: tuple[float, float, float] | None = None) -> int:
    """Closed loop of the library alone: the planner's route, the path tracker and the AV@R
    filter fly the double integrator across the scene (shared.planning.navigate);
    ground-truth contact checked at every step."""
    from services.demo import load_scene, start_goal
    from shared.params import Params
    from shared.planning.navigate import navigate
    from shared.safety.contact import GroundTruthContact
    from shared.safety.dynamics import make_model

    t0 = time.perf_counter()
    scene = load_scene(scene_name, ply, scale, translate, seed)
    prm = Params()
    print(f"demo: scene {scene.name}: {len(scene.map)} splats, built in {time.perf_counter() - t0:.1f} s")
    start, goal = start_goal(scene, seed)
    starts, goals = np.array([start]), np.array([goal])
    res = navigate(scene.map, starts[0], goals[0], make_model("drone"), prm, duration_s=duration_s)
    contact = GroundTruthContact(scene.map, prm.r_v)
    clear = np.array([contact.clearance(p)[0] for p in res.positions])
    min_clear = float(clear.min())
    out_dir.mkdir(parents=True, exist_ok=True)
    summary = {
        "mode": "in-process", "scene": scene.name, "ply": ply, "n_splats": len(scene.map), "start": starts[0].tolist(),
        "goal": goals[0].tolist(), "reached": res.reached, "reason": res.reason,
        "time_to_goal_s": None if math.isnan(res.t_goal_s) else res.t_goal_s,
        "collisions": int((clear < 0).sum()), "min_clearance_m": min_clear, "min_h_s": float(res.h_s.min()),
        "step_ms_median": float(np.median(res.step_ms)) if len(res.step_ms) else None,
        "step_ms_p90": float(np.percentile(res.step_ms, 90)) if len(res.step_ms) else None,
        "plan_ms": res.plan_ms, "grid_ms": res.grid_ms, "replans": res.replans,
        "qp_status": res.status_counts, "safety_modes": res.mode_counts, "params": prm.as_dict(),
        "commit": _git_commit(),
    }
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    rows = [{"t": k * res.dt, "p": p.tolist(), "v": v.tolist(), "clearance": float(c)}
            for k, (p, v, c) in enumerate(zip(res.positions, res.velocities, clear))]
    (out_dir / "trajectory.json").write_text(json.dumps(rows))
    verdict = f"reached the goal in {res.t_goal_s:.1f} s" if res.reached else f"did NOT reach the goal ({res.reason})"
    plans = ", ".join(f"{t:.0f}" for t in res.plan_ms)
    print(f"demo: {verdict}; min clearance {min_clear:.3f} m, min h_s {res.h_s.min():.3f} m, "
          f"filter step median {summary['step_ms_median']:.3f} ms, plan {plans} ms")
    print(f"demo: summary {out_dir / 'summary.json'}, trajectory {out_dir / 'trajectory.json'}")
    return 0 if res.reached and min_clear >= 0 else 1


def robot_goal(op: Any, t: Any, robot: str, xyz: list[float], tolerance: float, heading: float | None,
               wait: bool, timeout: float) -> int:
    """`goal --robot ID`: POST /robots/{id}/goals; with --wait, poll its status until it ends."""
    if not all(math.isfinite(v) for v in xyz):
        raise op.CliError("X Y Z must be finite numbers", 2)
    if not robot or any(c in robot for c in "/*?#$ ") or robot.startswith("@"):
        raise op.CliError(f"--robot: {robot!r} is not a robot id", 2)
    body: dict[str, Any] = {"position": xyz, "tolerance": tolerance}
    if heading is not None:
        body["heading"] = heading
    status, reply = op.request(t, "POST", f"/robots/{robot}/goals", body, auth=True)
    if status != 201:
        if status == 503:
            raise op.CliError(f"the controller of {robot} did not answer the gateway (HTTP 503)", 1)
        raise op._fail_http(status, reply, "goal")
    gid = reply["id"]
    print(f"goal {gid} of {robot}: {reply['status']} -> {xyz} (tolerance {tolerance} m)")
    if not wait:
        return 0
    t0 = time.monotonic()
    st = reply["status"]
    while time.monotonic() - t0 < timeout:
        time.sleep(0.5)  # polling the gateway's goal table
        code, rec = op.request(t, "GET", f"/robots/{robot}/goals/{gid}")
        if code == 200 and isinstance(rec, dict):
            st = rec.get("status", st)
            if st in ("reached", "aborted", "canceled", "unreachable"):
                print(f"goal {gid} of {robot}: {st} {rec.get('reason') or ''}".rstrip())
                return 0 if st == "reached" else 1
    print(f"goal {gid} of {robot}: still {st} after {timeout:g} s", file=sys.stderr)
    return 1


def scene_inspect(path: str, scale: float = 1.0, translate: tuple[float, float, float] | None = None) -> int:
    """Count, bounds, scales and opacities of a PLY; with scale/translate, of the map as loaded
    (x_world = scale * x_file + translate), as `up --ply FILE --scale S --translate X,Y,Z` loads it."""
    from shared.maps.ply import read_ply
    if not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"--scale: expected a positive number, got {scale}")
    m = read_ply(path, scale=scale, translation=None if translate is None else np.asarray(translate))
    if scale != 1.0 or translate is not None:
        print(f"(as loaded with --scale {scale:g}"
              + ("" if translate is None else f" --translate={','.join(f'{v:g}' for v in translate)}") + ")")
    lo, hi = m.bounds()
    sc = m.scales.max(axis=1)
    op = m.opacities
    print(f"{path}: {len(m)} splats, SH rest: {0 if m.sh_rest is None else m.sh_rest.shape[1] // 3} coeffs/channel")
    print(
        f"bounds min {np.round(lo, 4).tolist()} max {np.round(hi, 4).tolist()} extent {np.round(hi - lo, 4).tolist()}"
    )
    print("largest scale per splat [m]: " + ", ".join(f"p{q}={np.percentile(sc, q):.4g}" for q in (5, 50, 95, 100)))
    hist, edges = np.histogram(op, bins=10, range=(0, 1))
    print("opacity histogram:")
    for h, e0, e1 in zip(hist, edges[:-1], edges[1:]):
        print(f"  {e0:.1f}-{e1:.1f} {h:8d} {'#' * int(40 * h / max(hist.max(), 1))}")
    print(suggest_scale(lo, hi))
    return 0


ROBOT_RADIUS_M = 0.15  # Params.r_v: the robot the suggestion sizes the map for


def suggest_scale(lo: np.ndarray, hi: np.ndarray, robot_m: float = ROBOT_RADIUS_M) -> str:
    """A --scale that makes a robot of radius `robot_m` meaningful in the map: its largest extent
    becomes about 2 m (7 robot diameters) when it is under 5 diameters, 20 m when it is over 50 m, rounded
    to 1, 2 or 5 x 10^k; 1 when it already is in that range."""
    size = float(np.max(hi - lo))
    if not size > 0:
        return "scale: the map has no extent (one splat?)"
    lo_m, hi_m = 5 * 2 * robot_m, 50.0
    if lo_m <= size <= hi_m:
        return (f"scale: 1 (the map is {size:.3g} units across: as metres it is a "
                f"{size / (2 * robot_m):.0f}-robot-wide space for a {robot_m} m robot)")
    target = 7 * 2 * robot_m if size < lo_m else 20.0  # small: room to go around things; huge: a site
    raw = target / size
    k = math.floor(math.log10(raw))
    scale = min((m * 10.0 ** k for m in (1, 2, 5, 10)), key=lambda c: abs(math.log(c / raw)))
    ground = -float(lo[2]) * scale + 0.0  # no "-0"
    return (f"suggested: --scale {scale:g} (the map is {size:.3g} units across, {size * scale:.3g} m after scaling: "
            f"{size * scale / (2 * robot_m):.0f} diameters of a {robot_m} m robot); --translate=0,0,{ground:.3g} "
            f"puts its lowest splat on z = 0")


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line usage error: `splatpilot goal: error: ... (see `splatpilot goal --help`)`
    on stderr and exit status 2 (the subcommands' parsers are of this class too)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see `{self.prog} --help`)\n")


def _scene_name(text: str) -> str:
    from shared.maps.scenes import ALL_SCENE_NAMES

    if text not in ALL_SCENE_NAMES:
        raise argparse.ArgumentTypeError(f"unknown scene {text!r}; expected one of {', '.join(ALL_SCENE_NAMES)}")
    return text


def _xyz(text: str) -> tuple[float, float, float] | None:
    from services.demo import parse_xyz

    try:
        return parse_xyz(text, "X,Y,Z")
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _map_problem(a: argparse.Namespace) -> str | None:
    """--scale/--translate without --ply, a bad scale, a PLY that is not a file: the message, else None."""
    if a.ply is None and (a.scale != 1.0 or a.translate is not None):
        return "--scale and --translate apply to --ply (a built-in scene is already in metres)"
    if not (math.isfinite(a.scale) and a.scale > 0):
        return f"--scale: expected a positive number, got {a.scale}"
    if a.ply is not None and not Path(a.ply).is_file():
        return f"--ply {a.ply}: no such file"
    return None


def main(argv: list[str] | None = None) -> int:
    ap = _Parser(prog="splatpilot", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True, metavar="COMMAND")
    d = sub.add_parser("demo", help="the main job: a goal on a built-in scene, with a recording and a summary")
    d.add_argument("--in-process", action="store_true", help="run the library loop without the services")
    d.add_argument("--out", default="runs/demo")
    d.add_argument("--seed", type=int, default=0)

    def map_args(p: argparse.ArgumentParser, scene_default: str | None) -> None:
        src = p.add_mutually_exclusive_group()
        src.add_argument("--scene", default=scene_default, type=_scene_name,
                         help=f"a built-in scene (default: {scene_default or 'the graph var, stonehenge'})")
        src.add_argument("--ply", default=None, help="your own 3DGS PLY instead (docs/own_scene.md)")
        p.add_argument("--scale", type=float, default=1.0, help="with --ply: x_world = scale * x_file + translate")
        p.add_argument("--translate", type=_xyz, default=None, metavar="X,Y,Z",
                       help="with --ply: the translation [m] after scaling (write --translate=-1,0,0 for a leading -)")

    map_args(d, "stonehenge")
    s = sub.add_parser("scene", help="generate, convert or inspect scenes")
    s_sub = s.add_subparsers(dest="scene_cmd", required=True, metavar="inspect|generate")
    si = s_sub.add_parser("inspect")
    si.add_argument("path")
    si.add_argument("--scale", type=float, default=1.0, help="inspect the map as loaded with this scale")
    si.add_argument("--translate", type=_xyz, default=None, metavar="X,Y,Z", help="... and this translation [m]")
    sg = s_sub.add_parser("generate")
    sg.add_argument("name")
    sg.add_argument("out")
    sg.add_argument("--seed", type=int, default=0)

    def target_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("--url", help="gateway URL (default $SPLATPILOT_URL, else the `up` state file)")
        p.add_argument("--token", help="gateway token (default $SPLATPILOT_TOKEN, else the `up` state file)")
        p.add_argument("--state", help="state file of `splatpilot up` (default $SPLATPILOT_STATE or runs/up/up.json)")

    u = sub.add_parser("up", help="start the service graph through the supervisor; print the gateway URL and token")
    u.add_argument("--graph", default=str(Path(__file__).resolve().parents[1] / "deploy" / "graph.toml"))
    u.add_argument("--log-dir", default="runs/up", help="logs, recording and the state file (up.json) go here")
    u.add_argument("--port", type=int, default=8080, help="gateway port (0: a free one)")
    map_args(u, None)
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
    from services.navigate import add_arguments as navigate_arguments
    navigate_arguments(nv)
    b = sub.add_parser("bench", help="run a benchmark: python -m benchmarks.NAME [ARGS ...]")
    b.add_argument("name", nargs="?", help="a module of benchmarks/ (omit it for the list)")
    b.add_argument("args", nargs=argparse.REMAINDER, help="passed on to the benchmark")
    try:
        a = ap.parse_args(argv)
    except SystemExit as e:  # --help (0) or a usage error (2, one line on stderr)
        return e.code if isinstance(e.code, int) else 2
    if a.cmd in ("up", "demo") and (problem := _map_problem(a)):
        print(f"splatpilot {a.cmd}: error: {problem} (see `splatpilot {a.cmd} --help`)", file=sys.stderr)
        return 2
    from services import operator as op
    try:
        if a.cmd == "up":
            return op.cmd_up(a.graph, a.log_dir, a.port, a.scene, a.sets, a.token, a.detach, a.timeout,
                             ply=a.ply, scale=a.scale, translate=a.translate)
        if a.cmd == "down":
            return op.cmd_down(a.state)
        if a.cmd == "record":
            return op.cmd_record(a.state)
        if a.cmd == "bench":
            return op.cmd_bench(a.name, a.args)
        if a.cmd in ("goal", "cancel", "params", "status"):
            t = op.resolve_target(a.url, a.token, a.state)
            if a.cmd == "goal" and a.robot is not None:
                return robot_goal(op, t, a.robot, [a.x, a.y, a.z], a.tolerance, a.heading, a.wait, a.timeout)
            if a.cmd == "goal":
                return op.cmd_goal(t, [a.x, a.y, a.z], a.tolerance, a.heading, a.wait, a.timeout)
            if a.cmd == "cancel":
                return op.cmd_cancel(t, a.goal_id)
            if a.cmd == "params":
                return op.cmd_params(t, a.assignments)
            return op.cmd_status(t, a.json)
    except op.CliError as e:
        print(f"splatpilot {a.cmd}: {e}", file=sys.stderr)
        return e.code
    except KeyboardInterrupt:
        return 1
    try:
        if a.cmd == "navigate":
            from services.navigate import run as run_navigate
            return run_navigate(a)
        if a.cmd == "demo":
            if a.in_process:
                return demo_in_process(a.scene, Path(a.out), seed=a.seed, ply=a.ply, scale=a.scale,
                                       translate=a.translate)
            from services.demo import run_demo
            return run_demo(a.scene, Path(a.out), seed=a.seed, ply=a.ply, scale=a.scale, translate=a.translate)
        if a.cmd == "scene" and a.scene_cmd == "inspect":
            return scene_inspect(a.path, a.scale, a.translate)
        if a.cmd == "scene" and a.scene_cmd == "generate":
            from shared.maps.ply import write_ply
            from shared.maps.scenes import make_scene
            m = make_scene(a.name, seed=a.seed).map
            write_ply(a.out, m)
            print(f"wrote {a.out}: {len(m)} splats")
            return 0
    except (ValueError, FileNotFoundError) as e:
        print(f"splatpilot: {e}", file=sys.stderr)
        return 2
    return 2


if __name__ == "__main__":
    sys.exit(main())
