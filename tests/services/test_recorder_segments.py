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
