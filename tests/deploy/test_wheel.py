"""The package runs anywhere (issue 33 item 7): the wheel built from this tree (`pip wheel .`, not
editable) holds deploy/ and its data (graph.toml, the Zenoh configs, netns.sh); installed into a
fresh venv, `splatpilot demo --scene tiny` run from a directory outside the checkout reaches its
goal with 0 contacts. The venv reuses this interpreter's site-packages for the dependencies (a .pth
file), never the checkout: the code that runs is the wheel's."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from tests.helpers_proc import ROOT, child_env

pytestmark = pytest.mark.slow

DATA = ["deploy/graph.toml", "deploy/zenoh-router.json5", "deploy/zenoh-client.json5", "deploy/netns.sh",
        "deploy/supervisor.py", "services/gateway/static/index.html"]


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"  # a copy of the sources: the build's own files never land in the checkout
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, src / name)
    for pkg in ("deploy", "services", "shared"):
        shutil.copytree(ROOT / pkg, src / pkg, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", str(src), "--no-deps", "--no-build-isolation",
                        "-q", "-w", str(tmp / "dist")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    wheel = next((tmp / "dist").glob("splatpilot-*.whl"))
    names = set(zipfile.ZipFile(wheel).namelist())
    missing = [n for n in DATA if n not in names]
    assert not missing, f"not in the wheel: {missing}"
    venv = tmp / "v"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    site = next(venv.glob("lib/python*/site-packages"))
    deps = [p for p in sys.path if "site-packages" in p and Path(p).resolve() != ROOT.resolve()]
    (site / "splatpilot_test_deps.pth").write_text("\n".join(deps) + "\n")
    r = subprocess.run([str(venv / "bin" / "python"), "-m", "pip", "install", "-q", "--no-deps", str(wheel)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    return venv


def test_installed_wheel_runs_the_demo_outside_the_checkout(installed: Path, tmp_path: Path) -> None:
    where = subprocess.run([str(installed / "bin" / "python"), "-c", "import deploy, services; "
                            "print(deploy.__file__); print(services.__file__)"],
                           capture_output=True, text=True, cwd=tmp_path, timeout=60)
    assert where.returncode == 0, where.stderr
    assert all(str(ROOT) not in line for line in where.stdout.splitlines()), where.stdout  # the wheel's code
    env = child_env()
    env.pop("PYTHONPATH", None)
    r = subprocess.run([str(installed / "bin" / "splatpilot"), "demo", "--scene", "tiny", "--out", "demo"],
                       capture_output=True, text=True, cwd=tmp_path, env=env, timeout=400)
    assert r.returncode == 0, (r.stdout[-3000:], r.stderr[-3000:])
    summary = json.loads((tmp_path / "demo" / "summary.json").read_text())
    assert summary["goal_status"] == "reached", summary
    assert summary["collision_log_lines"] == 0 and summary["min_h_s"] >= 0, summary
