"""Router memory while senders of large messages come and go (a script, not a test).

    python -m benchmarks.router_memory [--cycles 8] [--shm on|off]

A Zenoh router (the bare zenoh package in router mode, as services.router runs it), three
steady clients that subscribe, and `--cycles` short-lived clients, one after another, each
publishing 5 messages of 8 KB to the steady ones and exiting. Prints the router's RSS after
each cycle. With --shm on (Zenoh's default) each sender's shared-memory pool stays mapped in
the router: ~19 MB per cycle, never returned (eclipse-zenoh/zenoh#2787); with --shm off
(shared.wire.config's setting for every splatpilot session) it stays flat.
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import time
from pathlib import Path

from benchmarks.results import archive_previous, latest

ROOT = Path(__file__).resolve().parents[1]
ROUTER = """
import sys, time, zenoh
c = zenoh.Config(); c.insert_json5("mode", '"router"'); c.insert_json5("listen/endpoints", f'["{sys.argv[1]}"]')
c.insert_json5("scouting/multicast/enabled", "false"); c.insert_json5("transport/shared_memory/enabled", sys.argv[2])
s = zenoh.open(c)
print("up", flush=True)
while True: time.sleep(1)
"""
CLIENT = """
import sys, time, zenoh
c = zenoh.Config(); c.insert_json5("mode", '"client"'); c.insert_json5("connect/endpoints", f'["{sys.argv[1]}"]')
c.insert_json5("transport/shared_memory/enabled", sys.argv[2])
s = zenoh.open(c)
if sys.argv[3] == "sub":
    subs = [s.declare_subscriber(f"bench/k{i}", lambda x: None) for i in range(10)]
    time.sleep(3600)
p = s.declare_publisher("bench/k0")
for _ in range(5):
    p.put(b"x" * 8000); time.sleep(0.005)
time.sleep(0.5)
s.close()
"""


def _rss_mb(pid: int) -> float:
    line = next(x for x in Path(f"/proc/{pid}/status").read_text().splitlines() if x.startswith("VmRSS"))
    return round(int(line.split()[1]) / 1024, 1)


def run(cycles: int, shm: str) -> list[float]:
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    ep = f"tcp/127.0.0.1:{sock.getsockname()[1]}"
    sock.close()
    flag = "true" if shm == "on" else "false"
    router = subprocess.Popen([sys.executable, "-c", ROUTER, ep, flag], stdout=subprocess.PIPE)
    assert router.stdout is not None and router.stdout.readline().strip() == b"up"
    steady = [subprocess.Popen([sys.executable, "-c", CLIENT, ep, flag, "sub"]) for _ in range(3)]
    try:
        time.sleep(2.0)
        rss = [_rss_mb(router.pid)]
        for _ in range(cycles):
            subprocess.run([sys.executable, "-c", CLIENT, ep, flag, "pub"], check=True, timeout=60)
            time.sleep(0.5)
            rss.append(_rss_mb(router.pid))
        return rss
    finally:
        for p in (*steady, router):
            p.kill()
            p.wait()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.router_memory", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cycles", type=int, default=8)
    ap.add_argument("--shm", default="on,off", help="on, off or on,off (each in its own router)")
    ap.add_argument("--out", default=str(latest("router_memory")))
    a = ap.parse_args(argv)
    out = {}
    for shm in a.shm.split(","):
        rss = run(a.cycles, shm.strip())
        out[shm] = {"router_rss_mb": rss, "growth_mb_per_sender": round((rss[-1] - rss[1]) / max(len(rss) - 2, 1), 2)}
        print(f"shm {shm}: router RSS MB after each sender {rss}; {out[shm]['growth_mb_per_sender']} MB per sender")
    from benchmarks.provenance import RUN_COMMIT, machine

    archive_previous(Path(a.out))
    Path(a.out).write_text(json.dumps({"machine": machine(), "commit": RUN_COMMIT, "cycles": a.cycles,
                                       "message": "5 x 8 KB per sender, 3 steady subscribers", "rows": out},
                                      indent=2) + "\n")
    print(f"router_memory: wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
