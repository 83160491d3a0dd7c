"""A plain Zenoh subscriber to the robot's state, with the `zenoh` and `msgpack` packages alone
(no splatpilot code): how another program can read the bus.

    python examples/zenoh_subscriber.py --log-dir runs/up [--count 20] [--key sim/state]

The bus is authenticated (docs/reference/security.md): a session without credentials is refused by the
router. Every run of the supervisor writes a read-only identity for tools,
`<log-dir>/zenoh-auth/operator.json` ({"users": {"operator": PASSWORD}, "default": "operator"});
this uses it for `transport.auth.usrpwd`. The router's endpoint is in
`<log-dir>/supervisor.state.json` ("router"). The operator identity may only subscribe and
send read-only queries: a put from it is dropped by the router.

A message is a msgpack envelope {"v": schema version, "kind", "body"} (docs/reference/wire.md); an array
is a map {"__nd__": true, "dtype", "shape", "data": bytes}.
Exit status: 0 when --count messages arrived, 1 otherwise.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import zenoh


def array_hook(obj: dict) -> object:
    if obj.get("__nd__") is True:
        return np.frombuffer(obj["data"], dtype=np.dtype(obj["dtype"])).reshape(obj["shape"])
    return obj


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--log-dir", required=True, help="the graph's log dir (splatpilot up --log-dir, default runs/up)")
    ap.add_argument("--key", default="sim/state", help="a key relative to <prefix>/<robot>/ (docs/reference/wire.md)")
    ap.add_argument("--prefix", default="splatpilot", help="the graph's [graph] prefix")
    ap.add_argument("--count", type=int, default=20)
    ap.add_argument("--timeout", type=float, default=30.0)
    a = ap.parse_args()
    log_dir = Path(a.log_dir)
    state = json.loads((log_dir / "supervisor.state.json").read_text())
    cred = json.loads((log_dir / "zenoh-auth" / "operator.json").read_text())
    user = cred["default"]

    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"client"')
    cfg.insert_json5("connect/endpoints", json.dumps([state["router"]]))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
    cfg.insert_json5("transport/auth/usrpwd/password", json.dumps(cred["users"][user]))
    key = f"{a.prefix}/{state['robot']}/{a.key}"

    got: list[dict] = []
    done = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        msg = msgpack.unpackb(sample.payload.to_bytes(), raw=False, object_hook=array_hook)
        got.append(msg)
        if len(got) <= 3 or len(got) % 10 == 0:
            b = msg["body"]
            x = b.get("x")
            print(f"{sample.key_expr} v{msg['v']} {msg['kind']}: "
                  + (f"x={np.round(np.asarray(x)[:3], 3).tolist()}" if x is not None else f"fields {sorted(b)}"))
        if len(got) >= a.count:
            done.set()

    with zenoh.open(cfg) as session:
        sub = session.declare_subscriber(key, on_sample)
        t0 = time.monotonic()
        done.wait(a.timeout)
        sub.undeclare()
    print(f"{len(got)} messages on {key} in {time.monotonic() - t0:.1f} s (as {user!r})")
    return 0 if len(got) >= a.count else 1


if __name__ == "__main__":
    sys.exit(main())
