"""Zenoh's own floor on this machine: a Python ping-pong between two processes (a script, not a test).

    python -m benchmarks.pingpong                      # 3000 round trips per topology at 200 Hz
    python -m benchmarks.pingpong --n 20000 --rate-hz 500 --out docs/experiments/pingpong/latest.json

Two processes, as the loop's services are: this one (the pinger) and an echo subprocess.
The pinger puts a sim.state-like message (shared.wire.codec.encode, ~230 B: stamp, t,
t_wall, x f8[6], position, u) on `bench/ping`; the echo decodes it, encodes it again
and puts it on `bench/pong` (what a service does with a message: the codec is in the
floor); the pinger takes the round trip from its put to its pong callback. One-way =
round trip / 2. Publishers are express (no batching), as the loop's are.

Topologies, the same as benchmarks/loop.py's:
  client  both are clients of a router (a `python -m services.router` subprocess): every
          hop is client -> router -> client, two TCP links
  peer    both are peers: they connect to the router, learn each other by gossip and link
          directly (one TCP link)
  peer_shm  as peer, with Zenoh shared memory enabled on both (transport.shared_memory);
          payloads below Zenoh's SHM threshold still travel inline, so for small messages
          this measures what enabling it costs, not a zero-copy path

Pacing: one ping every 1/rate_hz, waiting for the pong first (the loop also has one
message in flight per stage). Writes docs/experiments/pingpong/latest.json and prints a table;
record the load (loadavg before/after are in the JSON): run it alone.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from benchmarks.provenance import RUN_COMMIT, machine
from benchmarks.results import archive_previous, latest

ROOT = Path(__file__).resolve().parents[1]
PING, PONG = "bench/ping", "bench/pong"
TOPOLOGIES = ("client", "peer", "peer_shm")


def _config(topology: str, router: str):
    from shared.wire.config import zenoh_config

    if topology == "client":
        cfg = zenoh_config(connect=[router], mode="client")
    else:
        cfg = zenoh_config(connect=[router], listen=["tcp/127.0.0.1:0"], mode="peer")
    cfg.insert_json5("transport/shared_memory/enabled", "true" if topology == "peer_shm" else "false")
    return cfg


def _state_body(k: int) -> dict:
    return {"stamp": k, "seq": k, "t": 0.005 * k, "t_wall": time.time(), "x": np.zeros(6),
            "position": [0.0, 0.0, 1.0], "u": np.zeros(3), "model": "double_integrator"}


def echo(topology: str, router: str) -> int:
    """The echo process: decode every ping, encode it again, put it on the pong key."""
    import zenoh

    from shared.wire.codec import decode, encode

    stop = threading.Event()
    with zenoh.open(_config(topology, router)) as s:
        pub = s.declare_publisher(PONG, express=True)

        def on_ping(sample: zenoh.Sample) -> None:
            body = decode(sample.payload.to_bytes(), "sim.state")
            pub.put(encode("sim.state", body))

        s.declare_subscriber(PING, on_ping)
        print("echo: ready", flush=True)
        try:
            for line in sys.stdin:  # the pinger closes stdin to stop us
                if line.strip() == "stop":
                    break
        finally:
            stop.set()
    return 0


def run(topology: str, router: str, n: int, rate_hz: float, warmup: int = 200) -> dict:
    import zenoh

    from shared.wire.codec import decode, encode

    proc = subprocess.Popen([sys.executable, "-m", "benchmarks.pingpong", "--echo", topology, "--router", router],
                            cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None and proc.stdin is not None
        if "ready" not in proc.stdout.readline():
            raise RuntimeError("the echo process did not start")
        got = threading.Event()
        t_recv = [0.0]

        def on_pong(sample: zenoh.Sample) -> None:
            decode(sample.payload.to_bytes(), "sim.state")
            t_recv[0] = time.perf_counter()
            got.set()

        with zenoh.open(_config(topology, router)) as s:
            s.declare_subscriber(PONG, on_pong)
            pub = s.declare_publisher(PING, express=True)
            # wait until the echo answers (routes established; for peers, the direct link)
            deadline = time.monotonic() + 20
            while True:
                got.clear()
                pub.put(encode("sim.state", _state_body(0)))
                if got.wait(0.2):
                    break
                if time.monotonic() > deadline:
                    raise RuntimeError(f"{topology}: no pong in 20 s")
            time.sleep(1.0)  # a peer link may come up after the first answers went through the router
            peers = len(list(s.info.peers_zid()))
            rtt = np.empty(n)
            lost = 0
            period = 1.0 / rate_hz
            next_t = time.perf_counter()
            load0 = os.getloadavg()[0]
            for k in range(-warmup, n):
                next_t += period
                got.clear()
                t0 = time.perf_counter()
                pub.put(encode("sim.state", _state_body(k + warmup + 1)))
                if not got.wait(1.0):
                    lost += k >= 0
                    continue
                if k >= 0:
                    rtt[k] = t_recv[0] - t0
                wait = next_t - time.perf_counter()
                if wait > 0:
                    time.sleep(wait)
                else:
                    next_t = time.perf_counter()
            load1 = os.getloadavg()[0]
        proc.stdin.write("stop\n")
        proc.stdin.flush()
        proc.wait(20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    ok = rtt[: n][np.isfinite(rtt[: n])] * 1e3
    one = ok / 2.0

    def pct(a: np.ndarray, q: float) -> float:
        return round(float(np.percentile(a, q)), 4)

    return {"topology": topology, "n": n, "rate_hz": rate_hz, "lost": int(lost), "direct_peers": peers,
            "rtt_ms_p50": pct(ok, 50), "rtt_ms_p90": pct(ok, 90), "rtt_ms_p99": pct(ok, 99),
            "rtt_ms_max": round(float(ok.max()), 4),
            "one_way_ms_p50": pct(one, 50), "one_way_ms_p99": pct(one, 99),
            "payload_bytes": len(encode("sim.state", _state_body(1))),
            "loadavg_1min": [round(load0, 2), round(load1, 2)]}


def floor(topologies: list[str], n: int, rate_hz: float) -> list[dict]:
    """One row per topology (as run()), with a router of its own on a free loopback port; prints each row."""
    import socket

    with socket.socket() as sock:  # a free loopback port for the router
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    router_ep = f"tcp/127.0.0.1:{port}"
    env = {k: v for k, v in os.environ.items() if not k.startswith("SPLATPILOT_")}
    router = subprocess.Popen([sys.executable, "-m", "services.router", "--listen", router_ep], cwd=ROOT, env=env,
                              stdout=subprocess.PIPE, text=True)
    rows = []
    try:
        assert router.stdout is not None
        if "listening" not in router.stdout.readline():
            raise RuntimeError("the router did not start")
        for t in topologies:
            rows.append(run(t, router_ep, n, rate_hz))
            r = rows[-1]
            print(f"pingpong: {t:9s} one-way p50 {r['one_way_ms_p50']:.3f} ms p99 {r['one_way_ms_p99']:.3f} ms "
                  f"(rtt p50 {r['rtt_ms_p50']:.3f} p99 {r['rtt_ms_p99']:.3f} max {r['rtt_ms_max']:.2f}; "
                  f"lost {r['lost']}, direct peers {r['direct_peers']}, load {r['loadavg_1min']})", flush=True)
    finally:
        router.terminate()
        router.wait(20)
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.pingpong", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=3000, help="round trips per topology")
    ap.add_argument("--rate-hz", type=float, default=200.0)
    ap.add_argument("--topologies", default=",".join(TOPOLOGIES))
    ap.add_argument("--out", default=str(latest("pingpong")))
    ap.add_argument("--echo", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--router", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.echo:
        return echo(a.echo, a.router)
    topologies = [t.strip() for t in a.topologies.split(",") if t.strip()]
    bad = [t for t in topologies if t not in TOPOLOGIES]
    if bad:
        ap.error(f"--topologies: {bad[0]!r} is not one of {', '.join(TOPOLOGIES)}")
    rows = floor(topologies, a.n, a.rate_hz)
    doc = {"machine": machine(), "commit": RUN_COMMIT, "method": __doc__.split("\n\n")[1], "rows": rows}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    archive_previous(Path(a.out))
    Path(a.out).write_text(json.dumps(doc, indent=2) + "\n")
    print(f"pingpong: wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
