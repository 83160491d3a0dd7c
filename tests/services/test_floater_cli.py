"""Floaters, told (issue 31 item 5): `splatpilot scene inspect` names the opacity class of a known
floater cloud and suggests its bound as min_opacity; `splatpilot navigate` (a subprocess, as a
user runs it) warns that a start inside that cloud is floater-blocked and names the min_opacity
that frees it; a start blocked by a wall gets no floater advice."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from shared.maps.ply import read_ply, write_ply
from shared.maps.splatmap import SplatMap
from shared.safety.floaters import endpoint_checks, floater_report
from tests.helpers_proc import ROOT, child_env

CLOUD = np.array([1.0, 0.0, 1.2])  # the floater cloud's centre [m]
CLOUD_OPACITY = 0.08  # every floater's opacity: the class "< 0.1" holds exactly the cloud


def wall_and_cloud(seed: int = 0) -> SplatMap:
    """Two opaque walls (x = 0 and x = 2.5, 3 m x 2.5 m, flat 2 cm splats every 3 cm) and, between
    them, a cloud of 600 faint floaters (std-dev 0.2 m around CLOUD, 2 cm, opacity 0.08)."""
    rng = np.random.default_rng(seed)
    y, z = np.meshgrid(np.arange(-1.5, 1.5, 0.03), np.arange(0.0, 2.5, 0.03), indexing="ij")
    walls = [np.stack([np.full(y.size, x), y.ravel(), z.ravel()], axis=1) for x in (0.0, 2.5)]
    n_w = sum(len(w) for w in walls)
    # a splat flat in the wall's plane (x): its local z axis along x, a quarter turn about y
    wall_q = np.tile([np.cos(np.pi / 4), 0.0, np.sin(np.pi / 4), 0.0], (n_w, 1))
    cloud = CLOUD + rng.normal(0.0, 0.2, (600, 3))
    q = rng.normal(size=(600, 4))
    return SplatMap.from_activated(
        means=np.concatenate(walls + [cloud]), quats=np.concatenate([wall_q, q / np.linalg.norm(q, axis=1)[:, None]]),
        scales=np.concatenate([np.tile([0.02, 0.02, 0.002], (n_w, 1)), np.full((600, 3), 0.02)]),
        opacities=np.concatenate([np.full(n_w, 0.9), np.full(600, CLOUD_OPACITY)]),
        rgb=np.full((n_w + 600, 3), 0.5))


@pytest.fixture(scope="module")
def ply(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("floaters") / "wall_cloud.ply"
    write_ply(path, wall_and_cloud())
    return path


def test_the_report_names_the_cloud_s_class_and_suggests_its_bound(ply: Path) -> None:
    m = read_ply(ply)
    rep = floater_report(m, n_points=1500)
    by = {c.bound: c for c in rep.classes}
    assert by[0.05].n_dropped == 0 and by[0.05].gain == 0.0
    assert by[0.1].n_dropped == 600
    assert by[0.1].gain > 0.1  # the cloud takes more than a tenth of the box's free space
    assert by[0.2].gain == by[0.1].gain  # nothing more to drop until the walls' 0.9
    assert rep.suggested_min_opacity == 0.1


def test_scene_inspect_prints_the_floater_report(ply: Path, capsys) -> None:
    from services.cli.main import main

    assert main(["scene", "inspect", str(ply)]) == 0
    out = capsys.readouterr().out
    assert "floaters (the barrier's free space" in out
    line = next(x for x in out.splitlines() if x.strip().startswith("< 0.1 "))
    assert " 600 " in line
    assert "suggested: min_opacity 0.1 " in out


def test_endpoint_checks_tell_floaters_from_walls(ply: Path) -> None:
    m = read_ply(ply)
    inside, at_wall, clear = endpoint_checks(m, np.array([CLOUD, [0.05, 0.0, 1.2], [2.0, 0.0, 1.2]]))
    assert inside.floater_blocked and inside.frees_at == 0.1 and inside.h_all < 0
    assert at_wall.blocked and not at_wall.floater_blocked
    assert not clear.blocked


def navigate(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.cli", "navigate", *args], cwd=ROOT, env=child_env(),
                          capture_output=True, text=True, timeout=300)


def test_navigate_warns_of_a_start_in_floaters_and_names_the_min_opacity(ply: Path) -> None:
    r = navigate("--ply", str(ply), "--start", ",".join(map(str, CLOUD)), "--goal", "2.0,0,1.2", "--duration", "2")
    assert "Traceback" not in r.stderr, r.stderr
    warn = [x for x in r.stderr.splitlines() if x.startswith("warning: the start")]
    assert len(warn) == 1, r.stderr
    assert "floater-blocked" in warn[0] and "min_opacity 0.1" in warn[0]
    assert not any(x.startswith("warning: the goal") for x in r.stderr.splitlines())
    # with that min_opacity the cloud is gone: no warning, and the robot gets there
    r = navigate("--ply", str(ply), "--start", ",".join(map(str, CLOUD)), "--goal", "2.0,0,1.2", "--duration", "20",
                 "--min-opacity", "0.1")
    assert "warning:" not in r.stderr and r.returncode == 0, r.stdout + r.stderr


def test_navigate_with_the_opacity_aware_form(ply: Path, tmp_path: Path) -> None:
    """--opacity-level 0.1: the cloud (opacity 0.08) is no surface at that level, so a start inside it is not
    floater-blocked and the robot gets there, judged against the level sets; a bad level changes nothing."""
    out = tmp_path / "nav.json"
    r = navigate("--ply", str(ply), "--start", ",".join(map(str, CLOUD)), "--goal", "2.0,0,1.2", "--duration", "20",
                 "--opacity-level", "0.1", "--out", str(out))
    assert "warning:" not in r.stderr and r.returncode == 0, r.stdout + r.stderr
    doc = json.loads(out.read_text())
    assert doc["risk_form"] == "opacity" and doc["opacity_level"] == 0.1 and doc["reached"] and doc["contacts"] == 0
    assert doc["n_splats"] == len(wall_and_cloud()) - 600  # the walls alone
    # the level sets of the opaque walls (k = sqrt(2 ln 9) = 2.1 sigma) are thicker than the linear form's
    # 1.27 sigma: the clearance is judged against them
    assert doc["min_clearance_m"] >= 0.0
    r = navigate("--ply", str(ply), "--start", ",".join(map(str, CLOUD)), "--goal", "2.0,0,1.2",
                 "--opacity-level", "1.5", "--out", str(tmp_path / "bad.json"))
    assert r.returncode == 2 and "--opacity-level" in r.stderr and not (tmp_path / "bad.json").exists()
