"""Your own map with one flag and starts/goals derived from the scene: `up`/`demo --ply FILE --scale S
--translate X,Y,Z` become graph vars the map store and the simulator parse (no edited copy of the graph),
every built-in scene gets a start and a goal inside it, clear of its splats, and `scene inspect` suggests
a scale for a 0.15 m robot."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from deploy.graph import load_graph
from services.cli.scene_args import load_scene, map_sets, parse_xyz, start_goal
from shared.maps.ply import write_ply
from shared.maps.scenes import SCENE_NAMES, make_scene

GRAPH = Path(__file__).resolve().parents[2] / "deploy" / "graph.toml"


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_start_and_goal_inside_every_builtin_scene(name: str) -> None:
    sc = make_scene(name)
    start, goal = start_goal(sc)
    for p in (start, goal):
        assert np.all(np.asarray(p) >= sc.world_min) and np.all(np.asarray(p) <= sc.world_max), (name, p)
        assert p[2] == pytest.approx(sc.fly_height)
        assert sc.clearance(np.asarray([p]))[0] > 0.2
    assert np.linalg.norm(np.subtract(goal, start)) > sc.start_radius  # across the scene


def _args(cmd: list[str]) -> list[str]:
    return cmd[cmd.index("-m") + 2:]


def test_ply_flags_reach_map_store_and_simulator(tmp_path: Path) -> None:
    from services.map_store.__main__ import parse_args as map_store_args
    from services.simulator.__main__ import parse_args as simulator_args

    ply = tmp_path / "mine.ply"
    write_ply(ply, make_scene("tiny").map)
    sets = dict(kv.split("=", 1) for kv in map_sets(str(ply), 2.0, (0.0, 0.0, 0.5)))
    g = load_graph(GRAPH, tmp_path / "logs", sets)
    by_name = {s.name: s for s in g.services}
    ms = map_store_args(_args(by_name["map_store"].command))
    sim = simulator_args(_args(by_name["simulator"].command))
    for src in (ms.source, sim.map):
        assert src is not None and src.ply == str(ply.resolve()) and src.scene is None
        assert src.scale == 2.0 and src.translation == (0.0, 0.0, 0.5)
    default = {s.name: s for s in load_graph(GRAPH, tmp_path / "logs2").services}
    src = map_store_args(_args(default["map_store"].command)).source
    assert src.scene == "stonehenge" and src.ply is None and src.describe() == "scene:stonehenge"


def test_ply_scene_start_goal_and_cli_checks(tmp_path: Path, capsys) -> None:
    from services.cli.main import main

    ply = tmp_path / "mine.ply"
    write_ply(ply, make_scene("tiny").map)
    sc = load_scene(None, str(ply), 2.0, (1.0, 0.0, 0.0))
    lo, hi = sc.map.bounds()
    start, goal = start_goal(sc)
    assert start[0] < goal[0] and lo[2] <= start[2] <= hi[2]
    assert parse_xyz("1,2,3") == (1.0, 2.0, 3.0) and parse_xyz("") is None
    with pytest.raises(ValueError, match="--translate"):
        parse_xyz("1,2")
    for argv in (["up", "--scale", "2"], ["demo", "--ply", str(tmp_path / "none.ply")],
                 ["demo", "--ply", str(ply), "--scale", "-1"], ["up", "--ply", str(ply), "--scene", "tiny"],
                 ["demo", "--ply", str(ply), "--translate", "1,2"]):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err


def test_scene_inspect_suggests_a_scale(tmp_path: Path, capsys) -> None:
    from services.cli.main import main

    m = make_scene("tiny").map
    small = tmp_path / "small.ply"
    write_ply(small, m.transformed(scale=0.1))  # 18 cm across
    assert main(["scene", "inspect", str(small)]) == 0
    out = capsys.readouterr().out
    assert "suggested: --scale 10" in out and "--translate=0,0," in out
    assert main(["scene", "inspect", str(tmp_path / "x.ply")]) == 2
