"""`splatpilot navigate`: in-process plan + track + filter, as a user runs it (a subprocess)."""

import json
import subprocess
import sys

import numpy as np
import pytest

from shared.maps.data import DONUT_PLY_NAME, data_path, missing_reason
from tests.helpers_proc import ROOT, child_env

DONUT = data_path(DONUT_PLY_NAME)  # $SPLATPILOT_DATA/donut_mip_splatting.ply, else <repo>/data/...


def navigate(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.cli", "navigate", *args], cwd=ROOT, env=child_env(),
                          capture_output=True, text=True, timeout=timeout)


@pytest.mark.skipif(missing_reason(DONUT_PLY_NAME) is not None, reason=missing_reason(DONUT_PLY_NAME) or "")
def test_navigate_on_the_donut_ply_reaches_its_goal(tmp_path):
    out = tmp_path / "run.json"
    # the donut is 0.2 m across in its file: x20 gives metres, with its centre near (0.02, 0.12, 0.77)
    r = navigate("--ply", str(DONUT), "--scale", "20", "--translate=-0.02,-0.12,-0.77", "--start=-2.9,0.3,0.2",
                 "--goal", "2.9,-0.3,0.2", "--out", str(out))
    assert r.returncode == 0, r.stdout + r.stderr
    res = json.loads(out.read_text())
    for key in ("reached", "positions", "velocities", "status_counts", "t_goal_s", "step_ms_median", "plan_ms"):
        assert key in res
    assert res["reached"] and res["contacts"] == 0
    pos = np.array(res["positions"])
    assert pos.shape[1] == 3 and len(pos) == res["ticks"]
    assert np.linalg.norm(pos[-1] - np.array([2.9, -0.3, 0.2])) <= 0.3


def test_navigate_refuses_bad_input_with_exit_2():
    r = navigate("--scene", "tiny", "--start", "1,2", "--goal", "0,0,0.6")
    assert r.returncode == 2 and "--start" in r.stderr and "Traceback" not in r.stderr
    r = navigate("--scene", "tiny", "--start", "0,0,0.6", "--goal", "0,0,0.6", "--set", "eps=2")
    assert r.returncode == 2 and "eps" in r.stderr and "Traceback" not in r.stderr


def test_navigate_to_a_goal_inside_an_obstacle_exits_1_with_the_reason(tmp_path):
    from shared.maps.scenes import make_scene
    scene = make_scene("narrow_gap")
    m = scene.map.means[np.argmin(np.abs(scene.map.means[:, 2] - scene.fly_height) + np.abs(scene.map.means[:, 0]))]
    r = navigate("--scene", "narrow_gap", f"--start=-2,0,{scene.fly_height:.2f}",
                 "--goal=" + ",".join(f"{c:.3f}" for c in m), "--out", str(tmp_path / "r.json"))
    assert r.returncode == 1, r.stdout + r.stderr
    assert "goal_in_obstacle" in r.stdout
    res = json.loads((tmp_path / "r.json").read_text())
    assert res["reached"] is False and res["reason"] == "goal_in_obstacle"


def test_navigate_model_choices_are_the_registered_models():
    """--model offers every robot model of shared.safety.dynamics.MODELS (drone, the main job's, included)."""
    import argparse

    from services.cli.navigate import add_arguments
    from shared.safety.dynamics import MODELS

    p = argparse.ArgumentParser()
    add_arguments(p)
    model = next(a for a in p._actions if a.dest == "model")
    assert tuple(model.choices) == tuple(MODELS) and "drone" in model.choices
