"""Coordinates that begin with a minus sign (issue 33 item 7): `--start -1,0,1` works as `--start=-1,0,1`
on every command that takes a point or a vector (navigate --start/--goal/--translate, demo/up/scene
inspect --translate); argparse alone took "-1,0,1" for an option ("expected one argument")."""

from pathlib import Path

import pytest

from services.cli.main import main
from shared.maps.ply import write_ply
from shared.maps.scenes import make_scene


def run(args: list[str], capsys) -> tuple[int, str, str]:
    rc = main(args)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def test_navigate_start_and_goal_and_translate_with_a_space(capsys) -> None:
    # parsed: the error is the later check of the goal's value (two numbers), not argparse's
    rc, _, err = run(["navigate", "--scene", "tiny", "--start", "-1,0,1", "--goal", "-1,0"], capsys)
    assert rc == 2 and "expected one argument" not in err, err
    assert "--goal" in err and "'-1,0'" in err, err
    rc, _, err = run(["navigate", "--scene", "tiny", "--goal", "-1,0,1", "--start", "-1,0"], capsys)
    assert rc == 2 and "expected one argument" not in err and "--start" in err and "'-1,0'" in err, err
    rc, _, err = run(["navigate", "--ply", "/no/such.ply", "--translate", "-0.5,-1,0", "--start", "-1,0,1",
                      "--goal", "-2,0,1"], capsys)
    assert rc == 2 and "expected one argument" not in err and "/no/such.ply" in err, err


@pytest.mark.parametrize("cmd", ["demo", "up"])
def test_demo_and_up_translate_with_a_space(cmd: str, capsys) -> None:
    rc, _, err = run([cmd, "--ply", "/no/such.ply", "--translate", "-1,0,-2.5"], capsys)
    assert rc == 2 and "expected one argument" not in err, err
    assert "--ply /no/such.ply: no such file" in err, err
    # the value itself is still checked
    rc, _, err = run([cmd, "--ply", "/no/such.ply", "--translate", "-1,0"], capsys)
    assert rc == 2 and "X,Y,Z" in err, err


def test_scene_inspect_translate_with_a_space(tmp_path: Path, capsys) -> None:
    ply = tmp_path / "tiny.ply"
    write_ply(ply, make_scene("tiny").map)
    rc, out_eq, err = run(["scene", "inspect", str(ply), "--translate=-1,0,-2"], capsys)
    assert rc == 0, err
    rc, out_sp, err = run(["scene", "inspect", str(ply), "--translate", "-1,0,-2"], capsys)
    assert rc == 0 and "expected one argument" not in err, err
    assert out_sp == out_eq and "--translate=-1,0,-2" in out_sp


def test_other_tokens_are_left_alone(capsys) -> None:
    # a negative number that is an option's value still works; a non-number after --start is still an option
    rc, _, err = run(["navigate", "--scene", "tiny", "--start", "--goal", "1,2,3"], capsys)
    assert rc == 2 and "--start" in err, err
