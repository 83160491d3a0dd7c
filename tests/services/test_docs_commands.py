"""The commands of the docs run as written: every line of a ```sh block of docs/guide/own_scene.md
(one session, in order: inspect, up --ply --detach, goal --wait, status, record, down, demo) and
its python block, and the README's quick start on the tiny scene (`splatpilot demo` gets
`--scene tiny`; `bash deploy/install.sh` is what CI has just run). They run in a scratch
directory with `.venv` linked to the checkout's, so `runs/` stays out of the tree."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from shared.maps.data import DONUT_PLY_NAME, data_dir, missing_reason
from tests.helpers_proc import ROOT, child_env


def blocks(path: Path, lang: str) -> list[str]:
    """The ```lang fenced blocks of a markdown file."""
    return re.findall(rf"^```{lang}\n(.*?)^```", path.read_text(), flags=re.S | re.M)


def commands(path: Path) -> list[str]:
    """The commands of its sh blocks: one per line (a trailing backslash continues), comments dropped."""
    out: list[str] = []
    for block in blocks(path, "sh"):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.split(" #", 1)[0].strip()
            if line and not line.startswith("#"):
                out.append(line)
    return out


def run(cmd: str, cwd: Path, timeout: float) -> subprocess.CompletedProcess:
    r = subprocess.run(cmd, shell=True, cwd=cwd, env=child_env(), capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"{cmd}: rc={r.returncode}\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}"
    assert "Traceback" not in r.stderr, f"{cmd}:\n{r.stderr[-2000:]}"
    return r


@pytest.fixture
def scratch(tmp_path: Path) -> Path:
    os.symlink(ROOT / ".venv" if (ROOT / ".venv").exists() else Path(sys.prefix), tmp_path / ".venv")
    os.symlink(data_dir(), tmp_path / "data")  # the data files ($SPLATPILOT_DATA), as data/ in a checkout
    return tmp_path


def test_commands_are_extracted() -> None:
    own = commands(ROOT / "docs" / "guide" / "own_scene.md")
    assert any("scene inspect" in c for c in own) and any(" up --ply" in c for c in own)
    assert any(" goal " in c and "--wait" in c for c in own) and any(" down " in c for c in own)
    assert "bash deploy/install.sh" in commands(ROOT / "README.md")


@pytest.mark.slow
@pytest.mark.skipif(missing_reason(DONUT_PLY_NAME) is not None, reason=missing_reason(DONUT_PLY_NAME) or "")
def test_own_scene_commands_run_as_written(scratch: Path) -> None:
    cmds = commands(ROOT / "docs" / "guide" / "own_scene.md")
    started = False
    try:
        for cmd in cmds:
            r = run(cmd, scratch, timeout=150)
            if " up " in cmd and "--detach" in cmd:
                started = True
                assert "--state runs/donut/up.json" in r.stdout
            if " down " in cmd:
                started = False
            if " goal " in cmd:
                assert "reached in" in r.stdout
            if " record " in cmd:
                assert "run" in r.stdout and ".rrd" in r.stdout
    finally:
        if started:
            subprocess.run(".venv/bin/splatpilot down --state runs/donut/up.json", shell=True, cwd=scratch,
                           env=child_env(), capture_output=True, timeout=90)
    for code in blocks(ROOT / "docs" / "guide" / "own_scene.md", "python"):
        r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=child_env(), capture_output=True, text=True,
                           timeout=60)
        assert r.returncode == 0, r.stderr


@pytest.mark.slow
def test_readme_quick_start_on_the_tiny_scene(scratch: Path) -> None:
    for cmd in commands(ROOT / "README.md"):
        if cmd.startswith("bash deploy/install.sh"):
            continue  # CI installed the venv just before the tests
        if " demo" in cmd and "--scene" not in cmd and "--ply" not in cmd:
            cmd += " --scene tiny"
        r = run(cmd, scratch, timeout=150)
        if " demo" in cmd:
            assert "demo: goal reached" in r.stdout and "dashboard http://127.0.0.1:" in r.stdout
        if " record" in cmd:
            assert str(Path("runs/demo/logs/run.rrd")) in r.stdout
