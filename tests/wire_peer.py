"""A test-only relay service: forwards `test.msg` messages from --in to --out.

    python -m tests.wire_peer --name a --connect tcp/127.0.0.1:P --in KEY --out KEY

It appends its name to body["hops"], counts what it forwarded, and answers
`<root>/test/<name>/stats` with {"forwarded": n, "bad": {key: count}}. It declares
its liveliness token once its subscriber and queryable are in place.
"""

from __future__ import annotations

import argparse
import signal
import threading

from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--name", required=True)
    ap.add_argument("--connect", required=True)
    ap.add_argument("--in", dest="key_in", required=True)
    ap.add_argument("--out", dest="key_out", required=True)
    a = ap.parse_args()
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    keys = Keys("r0")
    forwarded = [0]
    with ServiceNode(a.name, keys, zenoh_config(connect=[a.connect])) as node:
        def relay(body: dict) -> None:
            forwarded[0] += 1
            node.publish(a.key_out, "test.msg", {**body, "hops": [*body.get("hops", []), a.name]})

        node.subscribe(a.key_in, "test.msg", relay)
        node.queryable(f"{keys.root}/test/{a.name}/stats",
                       lambda _body: {"forwarded": forwarded[0], "bad": dict(node.bad_messages)})
        node.announce()
        print(f"wire_peer {a.name}: ready", flush=True)
        stop.wait()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
