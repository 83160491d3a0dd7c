"""Issue 33, item 2 (the services' part), in process with real files: a service's own file write
that fails (a full disk: ENOSPC on a small tmpfs when this test may mount one; else a path that
cannot be written, EISDIR / ENOTDIR) never raises into its loop: the write stops, one log line
says so, and the fault is the heartbeat's degraded "disk" (ServiceNode.health_body), until a
later write lands. The simulator's state file, the controller's goal.json, the map store's
persistence, the recorder's free-space watch."""

from __future__ import annotations

import contextlib
import errno
import logging
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from services.controller.service import GoalFile
from services.diskfault import DiskFault
from services.map_store.persistence import Persistence
from services.simulator.config import SimulatorConfig
from services.simulator.simulation import Simulation
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode
from tests.helpers_proc import python_module, router, start_process, wait_until


@contextlib.contextmanager
def full_disk(d: Path, size: str = "1m") -> Iterator[Path | None]:
    """A small tmpfs at d, filled to the last byte by d/filler (None where it cannot be mounted)."""
    d.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(d)], capture_output=True)
    if r.returncode != 0:
        yield None
        return
    try:
        with open(d / "filler", "wb", buffering=0) as f, contextlib.suppress(OSError):
            while True:
                f.write(b"\0" * 65536)
        yield d
    finally:
        subprocess.run(["umount", "-l", str(d)], capture_output=True)


def _errors(caplog, text: str) -> list[str]:
    return [r.getMessage() for r in caplog.records if text in r.getMessage() and r.levelno >= logging.ERROR]


def test_disk_fault_logs_once_retries_after_a_while_and_recovers(caplog) -> None:
    fault = DiskFault("thing: file /x", logging.getLogger("t.disk"), retry_s=0.2)
    assert fault.may_try() and fault.reason is None
    with caplog.at_level(logging.INFO, logger="t.disk"):
        for _ in range(5):
            fault.failed(OSError(errno.ENOSPC, "No space left on device"))
        assert fault.reason == "thing: file /x: ENOSPC: No space left on device" and fault.failures == 5
        assert not fault.may_try()
        time.sleep(0.25)
        assert fault.may_try()
        fault.ok()
    assert fault.reason is None
    assert len(_errors(caplog, "thing: file /x")) == 1  # once, not per write
    assert any("writes again" in r.getMessage() for r in caplog.records)


def test_the_heartbeat_carries_the_degraded_reason() -> None:
    node = ServiceNode("simulator", Keys("r0"))  # never opened: the body is built without a session
    assert node.health_body()["degraded"] == {}
    node.degraded["disk"] = lambda: "simulator: state file /x: ENOSPC: No space left on device"
    node.degraded["broken"] = lambda: 1 / 0  # a provider that raises is left out
    assert node.health_body()["degraded"] == {"disk": "simulator: state file /x: ENOSPC: No space left on device"}


def test_the_simulator_ticks_on_when_its_state_file_cannot_be_written(tmp_path: Path, caplog) -> None:
    with full_disk(tmp_path / "disk") as disk:
        path = disk / "sim.state" if disk is not None else tmp_path / "a_dir"
        if disk is None:
            path.mkdir()  # os.open(dir, O_RDWR): EISDIR
        sim = Simulation(SimulatorConfig(x0=(0, 0, 1, 0.3, 0, 0), rate_hz=50, state_file=str(path)), None)
        with caplog.at_level(logging.INFO, logger="splatpilot.simulator"):
            for _ in range(200):
                sim.tick()
                sim.save_state()  # the service's loop: publish, save, wait, tick
        status = sim.status()
        assert status["ticks"] == 200 and np.linalg.norm(status["x"][3:]) == 0.0  # it went on (and braked)
        reason = status["degraded"]["disk"]
        assert str(path) in reason and ("ENOSPC" if disk is not None else "EISDIR") in reason, reason
        assert len(_errors(caplog, "state file")) == 1 and sim.disk.failures == 1  # one try per RETRY_S
        if disk is not None:  # space again: the next try writes, the fault clears
            (disk / "filler").unlink()
            sim.disk._next_try = 0.0
            sim.save_state()
            assert sim.disk.reason is None and sim.status()["degraded"] == {}


def test_a_full_disk_fails_the_state_file_at_open_not_at_a_later_write(tmp_path: Path) -> None:
    """Both slots are allocated when the file is made (posix_fallocate): a file made before the disk
    filled is written on; one made after fails at once (ENOSPC), not half-way."""
    from services.simulator.simulation import StateFile

    with full_disk(tmp_path / "disk", "64k") as disk:
        if disk is None:
            pytest.skip("cannot mount a tmpfs here (not root?)")
        (disk / "filler").unlink()
        sf = StateFile(str(disk / "early.state"))
        with open(disk / "filler", "wb", buffering=0) as f, contextlib.suppress(OSError):
            while True:
                f.write(b"\0" * 4096)
        for k in range(10):
            sf.write({"x": [k]})  # its pages were allocated: no ENOSPC
        assert StateFile.read(str(disk / "early.state")) == {"x": [9]}
        with pytest.raises(OSError) as e:
            StateFile(str(disk / "late.state"))
        assert e.value.errno == errno.ENOSPC


def test_the_controller_goal_file_is_degraded_and_lands_again(tmp_path: Path, caplog) -> None:
    blocker = tmp_path / "not_a_dir"
    blocker.write_text("x")  # goal.json's folder cannot be made under a file: ENOTDIR / EEXIST
    gf = GoalFile(blocker / "goal.json")
    with caplog.at_level(logging.INFO, logger="splatpilot.controller"):
        for status in ("planning", "active", "reached"):
            gf.put({"id": "g1", "status": status})
            assert gf.flush(10.0)
        assert gf.written == 0 and "goal file" in gf.disk.reason and gf.disk.failures == 3
        assert len(_errors(caplog, "goal file")) == 1
        gf.path = tmp_path / "ok" / "goal.json"
        gf.put({"id": "g2", "status": "active"})
        assert gf.flush(10.0) and gf.written == 1 and gf.disk.reason is None


def test_map_store_persistence_refuses_to_commit_on_a_full_disk_and_says_so(tmp_path: Path, caplog) -> None:
    with full_disk(tmp_path / "disk") as disk:
        pers = Persistence(disk if disk is not None else tmp_path / "persist")
        if disk is None:
            pers.state_path.mkdir()  # os.replace(tmp, state.json) onto a directory: EISDIR
            pers.log_path.mkdir()
        with caplog.at_level(logging.INFO, logger="splatpilot.map_store"):
            for v in (2, 3):
                with pytest.raises(OSError):
                    pers.save({"version": v}, np.zeros(100_000, dtype=np.float32))
                pers.append_log({"version": v, "op": "pos_var"})  # never raises
        assert "persist dir" in pers.degraded() and pers.fault.failures == 2
        assert len(_errors(caplog, "persist dir")) == 1 and len(_errors(caplog, "update log")) == 1
        assert not list(pers.dir.glob("*.tmp*"))  # no temporary file left behind


def test_a_simulator_process_that_cannot_write_its_state_file_runs_on_and_its_heartbeat_says_so(
        tmp_path: Path) -> None:
    keys = Keys("r0")
    state = tmp_path / "sim.state"
    state.mkdir()  # os.open(dir, O_RDWR): EISDIR on every try
    with router(tmp_path) as ep, ServiceNode("tester", keys, zenoh_config(connect=[ep])) as node:
        beats: list[dict] = []
        states: list[dict] = []
        node.watch_health(lambda b: beats.append(b) if b["service"] == "simulator" else None)
        node.subscribe(keys.sim_state, "sim.state", states.append)
        with start_process(python_module("services.simulator", "--connect", ep, "--rate-hz", "50",
                                         "--state-file", str(state)), tmp_path / "sim.log") as proc:
            beat = wait_until(lambda: next((b for b in reversed(beats) if b.get("degraded")), None), 30,
                              "a degraded heartbeat")
            assert "EISDIR" in beat["degraded"]["disk"] and str(state) in beat["degraded"]["disk"]
            n = len(states)
            wait_until(lambda: len(states) >= n + 50, 10, "50 more states")  # the loop goes on
            assert proc.log().count("writes stopped (degraded: disk)") == 1
            assert proc.stop() == 0, proc.log()
