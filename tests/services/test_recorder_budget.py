"""Issue 33, item 2: the recorder keeps its recording within a size budget (--max-bytes, default
256 MiB) and/or an age (--max-age): the oldest closed segments go first, the open one is kept;
and it stops writing (degraded: disk) while its disk is short of free space. Real rerun files
(the Segments class with a real recording), then a real recorder process behind a real router."""

from __future__ import annotations

import argparse
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from services.recorder.__main__ import byte_size, parse_args
from services.recorder.config import RecorderConfig
from services.recorder.entities import Recorder
from services.recorder.segments import BlueprintSource, Segments, open_recording
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode
from tests.helpers_proc import python_module, router, start_process, wait_until

KEYS = Keys("r0")


def _recording(path: Path, **budget):
    config = RecorderConfig(out=str(path), segment_s=10.0)
    blueprints = BlueprintSource("splatpilot")
    rec, _ = open_recording(path, blueprints=blueprints)
    writer = Recorder(rec, config)
    return writer, Segments(rec, path, config.segment_s, blueprints, **budget)


def _fill(writer: Recorder, k: int, n: int = 400) -> None:
    for i in range(n):
        s = n * k + i
        writer.handle("sim.state", {"stamp": s, "t": 0.02 * s, "position": [0.001 * s, 0.0, 1.0]})
        writer.handle("ctrl.telemetry", {"stamp": s, "t_state": 0.02 * s, "h_s": 0.3 + 1e-4 * i, "qp_ms": 0.2,
                                         "status": "ok"})


def test_segments_are_pruned_oldest_first_to_the_budget(tmp_path: Path) -> None:
    path = tmp_path / "run.rrd"
    earlier = tmp_path / "run.1.rrd"  # kept from an earlier run (open_recording renames it so)
    earlier.write_bytes(b"\0" * 50_000)
    os.utime(earlier, (time.time() - 3600, time.time() - 3600))
    (tmp_path / "other.part0001.rrd").write_bytes(b"\0" * 50_000)  # not this recording's: never touched
    writer, seg = _recording(path, max_bytes=10**9)
    sizes = []
    for k in range(12):
        _fill(writer, k)
        seg.started = -1e9  # due now
        closed = seg.maybe_rotate(writer)
        assert closed is not None
        sizes.append(closed.stat().st_size)
        time.sleep(0.01)  # distinct modification times
    assert seg.pruned == 0 and len(seg.closed_files()) == 13
    budget = int(np.mean(sizes) * 4.5)
    seg.max_bytes = budget
    _fill(writer, 12)
    seg.started = -1e9
    seg.maybe_rotate(writer)  # a rotation prunes
    kept = seg.closed_files()
    assert seg.total_bytes() <= budget, (seg.total_bytes(), budget)
    assert not earlier.exists()  # the oldest went first: the earlier run's file, then the first parts
    numbers = [int(p.name[len("run.part"):-len(".rrd")]) for p in kept]
    assert numbers == list(range(14 - len(numbers), 14)) and 2 <= len(numbers) <= 5, numbers  # the newest stay
    assert path.exists() and (tmp_path / "other.part0001.rrd").exists()
    assert seg.pruned == 14 - len(numbers) and seg.pruned_bytes > 0
    writer.close()


def test_segments_older_than_max_age_go_and_the_open_one_stays(tmp_path: Path) -> None:
    path = tmp_path / "run.rrd"
    writer, seg = _recording(path)
    for k in range(4):
        _fill(writer, k, 50)
        seg.started = -1e9
        seg.maybe_rotate(writer)
    now = time.time()
    for p, age in zip(seg.closed_files(), (7200, 5000, 10, 0)):
        os.utime(p, (now - age, now - age))
    os.utime(path, (now - 9999, now - 9999))  # the open segment: never removed
    seg.max_age_s = 3600.0
    removed = seg.prune()
    assert [p.name for p in removed] == ["run.part0001.rrd", "run.part0002.rrd"]
    assert [p.name for p in seg.closed_files()] == ["run.part0003.rrd", "run.part0004.rrd"] and path.exists()
    writer.close()


def test_a_disk_short_of_space_stops_the_writes_and_says_so(tmp_path: Path) -> None:
    path = tmp_path / "run.rrd"
    free = os.statvfs(tmp_path).f_bavail * os.statvfs(tmp_path).f_frsize
    writer, seg = _recording(path, min_free_bytes=free * 4)  # more than there is
    assert seg.check_space(now=0.0) is False and not seg.writing
    assert "ENOSPC" in seg.disk.reason and "MB free" in seg.disk.reason
    seg.started = -1e9
    assert seg.maybe_rotate(writer) is None  # nothing rotated while out of space
    seg.min_free_bytes = 1  # space again (above twice the floor): it writes on
    assert seg.check_space(now=1e12) is True and seg.disk.reason is None
    writer.close()


def test_sizes_and_the_budget_are_checked() -> None:
    assert byte_size("256M") == 256 * 1024**2 and byte_size("1GiB") == 1024**3 and byte_size("4096") == 4096
    assert byte_size("1.5k") == 1536 and byte_size("0") == 0
    for bad in ("lots", "-1M", "", "1X"):
        with pytest.raises(argparse.ArgumentTypeError):
            byte_size(bad)
    cfg = parse_args(["--out", "/tmp/x.rrd"])
    assert cfg.max_bytes == 256 * 1024**2 and cfg.max_age_s == 0.0 and cfg.min_free_bytes == 64 * 1024**2
    cfg = parse_args(["--out", "/tmp/x.rrd", "--max-bytes", "1G", "--max-age", "3600", "--min-free", "0"])
    assert (cfg.max_bytes, cfg.max_age_s, cfg.min_free_bytes) == (1024**3, 3600.0, 0)
    for bad in (dict(max_bytes=-1), dict(max_age_s=float("nan")), dict(min_free_bytes=1.5)):
        with pytest.raises(ValueError):
            RecorderConfig(out="/tmp/x.rrd", **bad)


def test_a_recorder_process_keeps_its_files_within_max_bytes(tmp_path: Path) -> None:
    out = tmp_path / "rec" / "run.rrd"
    budget = 120_000
    with router(tmp_path) as ep, \
            start_process(python_module("services.recorder", "--connect", ep, "--robot", "r0", "--out", str(out),
                                        "--segment-s", "0.5", "--max-bytes", str(budget), "--min-free", "1M"),
                          tmp_path / "recorder.log") as rec, \
            ServiceNode("test", KEYS, zenoh_config(connect=[ep])) as node:
        rec.wait_for_log("recorder: ready", timeout=30)
        t0 = time.monotonic()
        i = 0
        while time.monotonic() - t0 < 6.0:  # 6 s of 100 Hz states and telemetry: ~12 segments
            i += 1
            x = np.array([-1.2 + 0.001 * i, 0.0, 0.6, 0.05, 0.0, 0.0])
            node.publish(KEYS.sim_state, "sim.state", {"stamp": i, "seq": i, "t": 0.01 * i, "x": x,
                                                       "position": x[:3].tolist(), "braking": False})
            node.publish(KEYS.ctrl_telemetry, "ctrl.telemetry", {"stamp": i, "t_state": 0.01 * i, "h_s": 0.3,
                                                                 "qp_ms": 0.2, "status": "ok"})
            time.sleep(0.01)
        (status,) = wait_until(lambda: node.get(KEYS.recorder_status, "recorder.status", {}, timeout=5), 10,
                               "the recorder's status")
        parts = sorted(out.parent.glob("run.part*.rrd"))
        total = sum(p.stat().st_size for p in parts) + out.stat().st_size
        assert status["pruned"] >= 1 and status["degraded"] == {}, status
        assert total <= budget + out.stat().st_size, (total, budget)  # the open segment grows until it closes
        numbers = [int(p.name[len("run.part"):-len(".rrd")]) for p in parts]
        assert numbers == list(range(status["pruned"] + 1, status["pruned"] + 1 + len(numbers))), numbers  # newest
        assert rec.stop(signal.SIGINT) == 0, rec.log()
