"""The operator CLI as a user runs it: `splatpilot up --detach` starts the real graph (tiny
scene), then status / params / goal --wait / cancel / record / down as subprocesses
against it, checking output and exit codes (0 ok, 1 failure, 2 usage or input)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from shared.osutil import free_port
from tests.helpers_proc import ROOT, child_env

TOKEN = "cli-token"
START = "-1.2,0.0,0.6"
GOAL = ["-0.85", "0.85", "0.6"]  # along the tiny scene's free start circle (as test_graph.py)


def cli(*args: str, env: dict | None = None, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.cli", *args], cwd=ROOT, env=env or child_env(),
                          capture_output=True, text=True, timeout=timeout)


def test_usage_errors_without_a_graph(tmp_path: Path) -> None:
    env = child_env(SPLATPILOT_STATE=str(tmp_path / "none.json"))
    url = f"http://127.0.0.1:{free_port()}"
    r = cli("status", "--url", url, env=env)
    assert r.returncode == 1 and "cannot reach the gateway" in r.stderr and "splatpilot up" in r.stderr
    r = cli("params", "eps", "--url", url, "--token", "x", env=env)
    assert r.returncode == 2 and "NAME=VALUE" in r.stderr
    r = cli("goal", "1", "2", "3", "--url", url, env=env)  # no token anywhere
    assert r.returncode == 2 and "token" in r.stderr
    r = cli("goal", "1", "two", "3", env=env)
    assert r.returncode == 2  # argparse
    r = cli("bench", "no_such_bench", env=env)
    assert r.returncode == 2 and "available:" in r.stderr
    r = cli("down", env=env)
    assert r.returncode == 1 and "no state file" in r.stderr


@pytest.fixture(scope="module")
def up(tmp_path_factory: pytest.TempPathFactory):
    log_dir = tmp_path_factory.mktemp("cli") / "up"
    state = log_dir / "up.json"
    env = child_env(SPLATPILOT_STATE=str(state))
    r = cli("up", "--detach", "--port", "0", "--scene", "tiny", "--set", f"start={START}", "--log-dir", str(log_dir),
            "--token", TOKEN, env=env, timeout=200)
    assert r.returncode == 0, r.stdout + r.stderr
    try:
        yield {"env": env, "state": state, "log_dir": log_dir, "out": r.stdout}
    finally:
        if state.exists():
            d = cli("down", env=env, timeout=90)
            assert d.returncode == 0, d.stderr


def test_up_prints_url_and_token_and_writes_state(up) -> None:
    assert "gateway:   http://127.0.0.1:" in up["out"] and f"token:     {TOKEN}" in up["out"]
    s = json.loads(up["state"].read_text())
    assert s["token"] == TOKEN and s["url"].startswith("http://127.0.0.1:") and s["supervisor_pid"] > 0
    assert oct(up["state"].stat().st_mode & 0o777) == "0o600"
    r = cli("up", "--detach", "--log-dir", str(up["log_dir"]), env=up["env"])
    assert r.returncode == 1 and "already running" in r.stderr


def test_status_and_params(up) -> None:
    env = up["env"]
    r = cli("status", env=env)
    assert r.returncode == 0, r.stderr
    for name in ("controller", "safety", "simulator", "map_store", "gateway"):
        assert f"up   {name}" in r.stdout
    r = cli("params", env=env)
    assert r.returncode == 0 and "eps = 0.75" in r.stdout
    r = cli("params", "eps=1.5", env=env)
    assert r.returncode == 2 and "eps:" in r.stderr and "0.999" in r.stderr and "not applied" in r.stderr
    r = cli("params", "warp_drive=1", env=env)
    assert r.returncode == 2 and "warp_drive" in r.stderr
    r = cli("params", "eps=0.8", "--token", "wrong", env=env)
    assert r.returncode == 2 and "refused the token" in r.stderr
    r = cli("params", "eps=0.8", "perception=soft", env=env)
    assert r.returncode == 0 and "eps=0.8" in r.stdout, r.stderr
    r = cli("params", env=env)
    assert "eps = 0.8" in r.stdout and "(default 0.75)" in r.stdout


def test_goal_wait_cancel_record(up) -> None:
    env = up["env"]
    r = cli("goal", *GOAL, "--tolerance", "0.2", "--wait", "--timeout", "90", env=env)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "reached in" in r.stdout and "m to go" in r.stderr  # the progress bar
    r = cli("cancel", env=env)
    assert r.returncode == 0 and "no active goal" in r.stdout
    r = cli("goal", "-0.85", "-0.85", "0.6", env=env)  # no --wait: returns at once
    assert r.returncode == 0 and "active" in r.stdout
    gid = r.stdout.split()[1].rstrip(":")
    r = cli("cancel", gid, env=env)
    assert r.returncode == 0 and "canceled" in r.stdout, r.stdout + r.stderr
    r = cli("record", env=env)
    assert "run.rrd" in (r.stdout + r.stderr)


def test_examples_http_client_and_zenoh_subscriber(up) -> None:
    """examples/: the HTTP + WebSocket client flies a goal; the plain Zenoh subscriber reads sim/state
    as the run's read-only operator identity (zenoh-auth/operator.json of the log dir)."""
    env = up["env"]
    back = START.split(",")  # back to the start: the earlier tests left the robot near GOAL
    r = subprocess.run([sys.executable, "examples/http_client.py", "--state", str(up["state"]), "--goal", *back,
                        "--timeout", "90"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "a malformed goal -> 422" in r.stdout and "'field': 'position'" in r.stdout
    assert ": reached after" in r.stdout and "ctrl.telemetry" in r.stdout
    r = subprocess.run([sys.executable, "examples/zenoh_subscriber.py", "--log-dir", str(up["log_dir"]),
                        "--count", "10"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "10 messages on splatpilot/r0/sim/state" in r.stdout and "as 'operator'" in r.stdout


def test_down_stops_the_graph(up) -> None:
    env = up["env"]
    s = json.loads(up["state"].read_text())
    r = cli("down", env=env, timeout=90)
    assert r.returncode == 0, r.stderr
    assert not up["state"].exists()
    assert not Path(f"/proc/{s['supervisor_pid']}").exists() or \
        Path(f"/proc/{s['supervisor_pid']}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    r = cli("status", "--url", s["url"], env=env)
    assert r.returncode == 1


# every subcommand with malformed arguments: exit status 2 and one line on stderr, never a traceback
MALFORMED = [
    [], ["nosuch"], ["goal"], ["goal", "1", "2"], ["goal", "1", "two", "3"], ["goal", "1", "2", "3", "4"],
    ["goal", "1", "2", "3", "--tolerance", "x"],
    ["goal", "nan", "0", "0", "--token", "t", "--url", "http://127.0.0.1:9"],
    ["cancel", "a", "b"], ["params", "eps", "--token", "t", "--url", "http://127.0.0.1:9"],
    ["params", "=1", "--token", "t"], ["status", "extra"], ["record", "extra"], ["down", "extra"],
    ["up", "--port", "abc"], ["up", "--set", "novalue"], ["up", "--timeout"], ["up", "--scene", "nosuch"],
    ["demo", "--seed", "x"], ["demo", "--scene", "nosuch", "--in-process"], ["demo", "--scene", "nosuch"],
    ["demo", "extra"], ["scene"], ["scene", "nosuch"], ["scene", "inspect"], ["scene", "inspect", "/no/such.ply"],
    ["scene", "generate", "nosuch", "/tmp/x.ply"], ["scene", "generate", "tiny"], ["navigate"],
    ["navigate", "--scene", "tiny", "--start", "1,2", "--goal", "1,2,3"], ["bench"], ["bench", "no_such_bench"],
]


@pytest.mark.parametrize("args", MALFORMED, ids=lambda a: " ".join(a) or "(none)")
def test_malformed_arguments_one_line_rc2(args: list[str], tmp_path: Path, monkeypatch, capsys) -> None:
    from services.cli.main import main

    monkeypatch.setenv("SPLATPILOT_STATE", str(tmp_path / "none.json"))
    for var in ("SPLATPILOT_URL", "SPLATPILOT_TOKEN"):
        monkeypatch.delenv(var, raising=False)
    rc = main(args)
    err = capsys.readouterr().err
    assert rc == 2, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith("splatpilot")


@pytest.mark.parametrize("cmd", ["demo", "up", "down", "goal", "cancel", "params", "status", "record", "navigate",
                                 "bench", "scene", "scene inspect", "scene generate"])
def test_every_help_works(cmd: str, capsys) -> None:
    from services.cli.main import main

    assert main([*cmd.split(), "--help"]) == 0
    assert "usage: splatpilot" in capsys.readouterr().out


def test_goal_usage_error_as_a_subprocess(tmp_path: Path) -> None:
    r = cli("goal", "1", "2", env=child_env(SPLATPILOT_STATE=str(tmp_path / "none.json")))
    assert r.returncode == 2 and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "Z" in r.stderr and "--help" in r.stderr


def test_token_message_names_the_state_file_elsewhere(tmp_path: Path, monkeypatch, capsys) -> None:
    """A graph started with `up --log-dir runs/donut`: `goal` without --state says to pass it."""
    import os

    from services.cli.main import main

    monkeypatch.chdir(tmp_path)
    for var in ("SPLATPILOT_URL", "SPLATPILOT_TOKEN", "SPLATPILOT_STATE"):
        monkeypatch.delenv(var, raising=False)
    (tmp_path / "runs" / "donut").mkdir(parents=True)
    (tmp_path / "runs" / "donut" / "up.json").write_text(json.dumps(
        {"url": "http://127.0.0.1:9", "token": "t", "supervisor_pid": os.getpid(), "log_dir": "runs/donut"}))
    assert main(["goal", "3", "0", "0.5"]) == 2
    err = capsys.readouterr().err
    assert "--state runs/donut/up.json" in err and len(err.strip().splitlines()) == 1, err


def test_record_finds_up_and_demo_recordings(tmp_path: Path, monkeypatch, capsys) -> None:
    """`record` looks where the graph's recorder writes (its --out in deploy/graph.toml: <log-dir>/run.rrd):
    runs/up/run.rrd for `up`, runs/demo/logs/run.rrd (+ segments) for `demo`; a hint for a machine without
    a display."""
    from services.cli.main import main
    from services.cli.recording import recording_out

    assert recording_out(None, "/x/logs") == Path("/x/logs/run.rrd")
    monkeypatch.chdir(tmp_path)
    for var in ("SPLATPILOT_STATE", "DISPLAY", "WAYLAND_DISPLAY"):
        monkeypatch.delenv(var, raising=False)
    assert main(["record"]) == 1
    err = capsys.readouterr().err
    assert "no recording yet" in err and "runs/demo/logs/run.rrd" in err and "runs/up/run.rrd" in err
    (tmp_path / "runs" / "up").mkdir(parents=True)
    (tmp_path / "runs" / "up" / "run.rrd").write_bytes(b"x" * 1000)
    (tmp_path / "runs" / "demo" / "logs").mkdir(parents=True)
    (tmp_path / "runs" / "demo" / "logs" / "run.part0001.rrd").write_bytes(b"x")
    (tmp_path / "runs" / "demo" / "logs" / "run.rrd").write_bytes(b"x")
    assert main(["record"]) == 0
    out = capsys.readouterr().out
    assert str(tmp_path / "runs" / "up" / "run.rrd") in out
    assert str(tmp_path / "runs" / "demo" / "logs" / "run.part0001.rrd") in out
    assert "open it with: rerun " in out and "--serve-web" in out
