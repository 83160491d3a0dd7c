"""The router's memory stays flat while processes that send large messages come and go.

With Zenoh's shared memory on (its default), every process that once sent a message above
~3 KB left its 16 MiB pool mapped in the router: +19 MB per sender restart, the memory steps
of the chaos soak (eclipse-zenoh/zenoh#2787). shared.wire.config turns it off in every session.
"""

from __future__ import annotations

import sys
import threading
from pathlib import Path

from shared.wire.config import zenoh_config
from tests.helpers_proc import router, start_process, wait_until

SENDER = """
import sys, time, zenoh
from shared.wire.config import zenoh_config
with zenoh.open(zenoh_config(connect=[sys.argv[1]], user="tester")) as s:
    for k in range(40):  # BLOCK: a burst of puts is not dropped by congestion control on a loaded machine
        s.put(sys.argv[2], bytes([k % 256]) * 20000, congestion_control=zenoh.CongestionControl.BLOCK)
    print("sent", flush=True)
    time.sleep(float(sys.argv[3]))  # until the test has them (shared memory is read from the sender's pool)
"""


def _pid_of_router(endpoint: str) -> int:
    """The router process started with --listen endpoint (from /proc/*/cmdline)."""
    for d in Path("/proc").iterdir():
        try:
            args = (d / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"services.router" in args and endpoint.encode() in args:
            return int(d.name)
    raise AssertionError(f"no router process listening on {endpoint}")


def _rss_mb(pid: int) -> float:
    line = next(x for x in Path(f"/proc/{pid}/status").read_text().splitlines() if x.startswith("VmRSS"))
    return int(line.split()[1]) / 1024


def test_senders_of_large_messages_leave_no_memory_in_the_router(tmp_path: Path) -> None:
    import zenoh
    assert zenoh_config().get_json("transport/shared_memory/enabled") == "false"
    pass
    key = "splatpilot/r0/test/big"
    with router(tmp_path) as endpoint:
        router_pid = _pid_of_router(endpoint)
        got = []
        lock = threading.Lock()

        def on_sample(sample: zenoh.Sample) -> None:
            with lock:
                got.append(len(sample.payload.to_bytes()))

        with zenoh.open(zenoh_config(connect=[endpoint], user="tester")) as session:
            sub = session.declare_subscriber(key, on_sample)
            rss = []
            for n in range(5):
                proc = start_process([sys.executable, "-c", SENDER, endpoint, key, "1.0"], tmp_path / f"sender{n}.log")
                with proc:
                    proc.wait_for_log("sent", timeout=30)
                    wait_until(lambda n=n: len(got) >= 40 * (n + 1) * 0.9, 10, f"sender {n}'s messages")
                    assert proc.popen.wait(timeout=15) == 0
                rss.append(_rss_mb(router_pid))
            sub.undeclare()
    assert all(size == 20000 for size in got)
    # after the first sender (warm-up), four more add < 8 MB in all (with shared memory: ~76 MB)
    assert rss[-1] - rss[0] < 8.0, rss
