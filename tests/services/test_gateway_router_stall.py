"""A stalled router is not a stall of everyone (issue 33 item 6): a real router, two fake services
(tests/fake_service.py, their heartbeats every 0.1 s) and a real gateway, all clients of the router.
A 6 s SIGSTOP of the router silences every heartbeat at once: /health reports the router
unreachable and the others 'unknown', never stalled (before, its own heartbeat, which comes
back through its own session, made the gateway believe the bus was up and flag them all);
after SIGCONT everyone is heard again and nothing is stalled."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

from shared.osutil import free_port
from tests.gateway_helpers import start_gateway
from tests.helpers_proc import child_env, python_module, start_process, wait_until

FAKES = ("fake_a", "fake_b")


def test_router_sigstop_is_not_a_stall_of_the_others(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with start_process(python_module("services.router", "--listen", endpoint, "--robot", "r0"),
                       tmp_path / "router.log") as rt:
        rt.wait_for_log("router: listening")
        fakes = [start_process(python_module("tests.fake_service", "--name", n, "--zenoh-connect", endpoint),
                               tmp_path / f"{n}.log", env=child_env()) for n in FAKES]
        gw = start_gateway(tmp_path, endpoint)
        try:
            for f in fakes:
                f.wait_for_log("ready pid=")

            def health() -> dict:
                return gw.http.get("/health", timeout=5).json()  # type: ignore[no-any-return]

            def all_ok() -> bool:
                h = health()
                hb = h["heartbeats"]
                return (all(n in hb and hb[n]["state"] == "ok" for n in FAKES) and h["router"]["reachable"]
                        and not h["stalled"])

            wait_until(all_ok, 15, "both fake services heard, nothing stalled", interval=0.1)
            time.sleep(3.5)  # past the stall watch's grace after the first heartbeats
            os.kill(rt.pid, signal.SIGSTOP)
            seen: list[dict] = []
            try:
                t_end = time.monotonic() + 6.0
                while time.monotonic() < t_end:
                    seen.append(health())
                    time.sleep(0.2)
            finally:
                os.kill(rt.pid, signal.SIGCONT)
            flagged = [(i, h["stalled"]) for i, h in enumerate(seen) if set(FAKES) & set(h["stalled"])]
            assert not flagged, flagged[:3]
            late = seen[len(seen) // 2:]  # (3 s and more into the stop)
            assert late and all(not h["router"]["reachable"] and "router" in h["stalled"] for h in late), late[-1]
            for h in late:
                assert all(h["heartbeats"][n]["state"] == "unknown" and not h["heartbeats"][n]["stalled"]
                           for n in FAKES), h["heartbeats"]
                assert "stalled or unreachable" in h["router"]["reason"]
                assert h["heartbeats"]["gateway"]["state"] == "ok"
            wait_until(all_ok, 15, "everyone heard again after SIGCONT, nothing stalled", interval=0.1)
        finally:
            gw.http.close()
            assert gw.proc.stop() == 0, gw.proc.log()[-2000:]
            for f in fakes:
                f.stop()
