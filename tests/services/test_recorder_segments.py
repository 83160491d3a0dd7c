"""Recorder segments (issue 14): with --segment-s the recording is closed every few seconds
as run.part<k>.rrd; after a kill -9 every closed part passes `rerun rrd verify` and the open
segment holds at most the last few seconds."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode
from tests.helpers_proc import python_module, router, start_process, wait_until

RERUN = str(Path(sys.executable).parent / "rerun")


def test_closed_segments_survive_a_kill(tmp_path):
    out = tmp_path / "rec" / "run.rrd"
    with router(tmp_path) as ep, \
            start_process(python_module("services.map_store", "--connect", ep, "--scene", "tiny"),
                          tmp_path / "map_store.log") as store, \
            start_process(python_module("services.recorder", "--connect", ep, "--robot", "r0", "--out", str(out),
                                        "--segment-s", "1.5"), tmp_path / "recorder.log") as rec:
        store.wait_for_log("ready", timeout=60)
        rec.wait_for_log("recorder: ready", timeout=30)
        with ServiceNode("test", Keys("r0"), zenoh_config(connect=[ep])) as node:
            t0 = time.monotonic()
            i = 0
            while time.monotonic() - t0 < 5.0:  # ~5 s of states: three closed parts, one open
                i += 1
                x = np.array([-1.2 + 0.001 * i, 0.0, 0.6, 0.05, 0.0, 0.0])
                node.publish(node.keys.sim_state, "sim.state", {"stamp": i, "seq": i, "t": 0.02 * i, "x": x,
                                                                "position": x[:3].tolist(), "braking": False})
                time.sleep(0.02)
            parts = wait_until(lambda: sorted(out.parent.glob("run.part*.rrd")) if len(
                list(out.parent.glob("run.part*.rrd"))) >= 2 else None, 10, "two closed segments")
            os.kill(rec.pid, signal.SIGKILL)
            rec.popen.wait(10)
    assert out.exists()  # the open segment (no footer: a kill -9 loses it, at most segment_s of data)
    for part in parts:
        v = subprocess.run([RERUN, "rrd", "verify", str(part)], capture_output=True, text=True, timeout=60)
        assert v.returncode == 0, (part, v.stdout, v.stderr)


def _threads() -> int:
    return len(os.listdir("/proc/self/task"))


def test_rotation_leaves_no_state_behind(tmp_path):
    """Each rotation used to leave one rerun blueprint stream behind (two threads, ~0.9 MB: the
    recorder's ~6 MB/min in the chaos soak): 40 rotations leave the thread count where it was,
    every closed part still carries the blueprint and passes `rerun rrd verify`, and the
    writer's per-entity state stays bounded however many states pass."""
    from services.recorder.config import RecorderConfig
    from services.recorder.entities import Recorder
    from services.recorder.segments import BlueprintSource, Segments, open_recording

    path = tmp_path / "run.rrd"
    config = RecorderConfig(out=str(path), segment_s=10.0, traj_segment=20)
    blueprints = BlueprintSource("splatpilot")
    rec, _ = open_recording(path, blueprints=blueprints)
    writer = Recorder(rec, config)
    segments = Segments(rec, path, config.segment_s, blueprints)
    counts = []
    for k in range(40):
        for i in range(50):
            n = 50 * k + i
            writer.handle("sim.state", {"stamp": n, "t": 0.02 * n, "position": [0.03 * n, 0.0, 1.0]})
            writer.handle("ctrl.telemetry", {"stamp": n, "t_state": 0.02 * n, "h_s": 0.3, "qp_ms": 0.2,
                                             "status": "ok" if i else "brake"})
            writer.handle("eig.directions", {"stamp": n, "d_pi": [1, 0, 0], "d_eta": [0, 1, 0]})
        segments.started = -1e9  # due now
        assert segments.maybe_rotate(writer) is not None
        counts.append(_threads())
        assert len(writer._segment) <= config.traj_segment
        assert all(not ticks for ticks, _, _ in writer._cols.rows.values())  # sent and released
    writer.close()
    assert writer.errors == 0
    assert counts[-1] <= counts[4], counts  # was +2 threads per rotation
    assert set(writer._cols.rows) == {"world/robot", "barrier/h_s", "qp/qp_ms"}  # one buffer per entity
    assert writer._segment_k == 2000 // (config.traj_segment - 1)  # states logged: the segments rolled on
    parts = sorted(tmp_path.glob("run.part*.rrd"))
    assert len(parts) == 40
    for part in (parts[0], parts[20], parts[-1]):
        v = subprocess.run([RERUN, "rrd", "verify", str(part)], capture_output=True, text=True, timeout=60)
        assert v.returncode == 0, (part, v.stdout, v.stderr)
        shown = subprocess.run([RERUN, "rrd", "print", "-v", str(part)], capture_output=True, text=True, timeout=60)
        assert "blueprint" in (shown.stdout + shown.stderr).lower(), part  # the file opens with its layout


def test_inbox_is_bounded_and_counts_what_it_drops():
    """The callbacks' hand-off to the writer: a writer that falls behind never holds more than
    max_queued messages; the newest beyond that are dropped and counted per topic, the queued ones
    come out in order."""
    from services.recorder.config import RecorderConfig
    from services.recorder.service import Inbox

    box = Inbox(3)
    assert [box.offer("sim.state", {"stamp": i}) for i in range(5)] == [True, True, True, False, False]
    assert box.offer("ctrl.telemetry", {}) is False
    assert box.qsize() == 3 and box.dropped == {"sim.state": 2, "ctrl.telemetry": 1}
    assert [box.get_nowait()[1]["stamp"] for _ in range(3)] == [0, 1, 2]
    assert box.offer("sim.state", {"stamp": 9}) is True
    assert RecorderConfig(out="x.rrd").max_queued >= 1000
    import pytest

    with pytest.raises(ValueError, match="max_queued"):
        RecorderConfig(out="x.rrd", max_queued=0)
