"""A test-only service for the supervisor tests.

    python -m tests.fake_service --name a --zenoh-connect tcp/127.0.0.1:P [--robot r0]
        [--tag T] [--exit-after S --exit-code N] [--background-thread]

Declares the liveliness token `alive/<name>` via ServiceNode, prints
"fake_service <name>: ready pid=<pid> tag=<tag>", and exits:
- with code 0 on SIGINT/SIGTERM (closing its session);
- with the code in the body of a message on `<root>/test/<name>/crash` ({"code": n});
- with --exit-code after --exit-after seconds (measured from the token's declaration).
With --background-thread it also starts a thread that calls services.common.background_thread
(as a loop service's map loader does) and prints "fake_service <name>: background tid=<tid>".
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading

from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--name", required=True)
    ap.add_argument("--zenoh-connect", required=True)
    ap.add_argument("--robot", default="r0")
    ap.add_argument("--tag", default="")
    ap.add_argument("--exit-after", type=float, default=None)
    ap.add_argument("--exit-code", type=int, default=0)
    ap.add_argument("--background-thread", action="store_true")
    a = ap.parse_args()
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    keys = Keys(a.robot)
    code = [0]
    with ServiceNode(a.name, keys, zenoh_config(connect=a.zenoh_connect.split(","))) as node:
        def crash(body: dict) -> None:
            sys.stdout.flush()
            os._exit(int(body.get("code", 1)))  # an abrupt crash: no clean close

        node.subscribe(f"{keys.root}/test/{a.name}/crash", None, crash)
        node.announce()
        if a.background_thread:
            from services.common import background_thread

            def background() -> None:
                background_thread()
                print(f"fake_service {a.name}: background tid={threading.get_native_id()}", flush=True)
                stop.wait()

            threading.Thread(target=background, daemon=True).start()
        print(f"fake_service {a.name}: ready pid={os.getpid()} tag={a.tag}", flush=True)
        if a.exit_after is not None and not stop.wait(a.exit_after):
            code[0] = a.exit_code
        else:
            stop.wait()
    print(f"fake_service {a.name}: exit {code[0]}", flush=True)
    return code[0]


if __name__ == "__main__":
    raise SystemExit(main())
