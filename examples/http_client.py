"""A client of the gateway's HTTP API and /telemetry WebSocket, with nothing but the standard
library and `websockets` (both in the project's venv).

    python examples/http_client.py --url http://127.0.0.1:8080 --token TOKEN --goal 1.0 0.5 0.6
    python examples/http_client.py --state runs/up/up.json --goal 1.0 0.5 0.6   # URL + token of `splatpilot up`

It reads GET /health and GET /params, sends the goal with POST /goals (the token as
`Authorization: Bearer ...`; a 422 body is {"detail": [{"field", "error"}]}), then follows the
WebSocket (JSON records {"topic", "body"}: ctrl.telemetry, ctrl.goal_status, sim.state, ...)
until the goal is reached or aborted, polling GET /goals/{id}. Every route and body is in the
gateway's OpenAPI schema: http://127.0.0.1:8080/docs (or /openapi.json).
Exit status: 0 reached, 1 not reached / gateway error.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
import urllib.error
import urllib.request


def call(url: str, method: str, path: str, token: str | None = None, body: object = None) -> tuple[int, object]:
    headers = {"Content-Type": "application/json"}
    if token:
        headers["Authorization"] = f"Bearer {token}"
    req = urllib.request.Request(url + path, method=method, headers=headers,
                                 data=None if body is None else json.dumps(body).encode())
    try:
        with urllib.request.urlopen(req, timeout=30) as r:
            return r.status, json.loads(r.read() or b"null")
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read() or b"null")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--url", default=None)
    ap.add_argument("--token", default=None)
    ap.add_argument("--state", default=None, help="a `splatpilot up` state file: its url and token")
    ap.add_argument("--goal", nargs=3, type=float, required=True, metavar="C")
    ap.add_argument("--tolerance", type=float, default=0.2)
    ap.add_argument("--timeout", type=float, default=90.0)
    a = ap.parse_args()
    url, token = a.url, a.token
    if a.state:
        with open(a.state) as f:
            st = json.load(f)
        url, token = url or st["url"], token or st["token"]
    url = (url or "http://127.0.0.1:8080").rstrip("/")

    code, health = call(url, "GET", "/health")
    print(f"health {code}: " + ", ".join(f"{n}={'up' if s['alive'] else 'DOWN'}"
                                        for n, s in health["services"].items()))  # type: ignore[index]
    code, params = call(url, "GET", "/params")
    print(f"params v{params['version']}: eps={params['params']['eps']}, r_v={params['params']['r_v']}")  # type: ignore[index]
    code, bad = call(url, "POST", "/goals", token, {"position": [0, 0], "tolerance": a.tolerance})
    print(f"a malformed goal -> {code}: {bad}")  # 422 {"detail": [{"field": "position", "error": ...}]}
    code, goal = call(url, "POST", "/goals", token, {"position": a.goal, "tolerance": a.tolerance})
    if code != 201:
        print(f"POST /goals -> {code}: {goal}", file=sys.stderr)
        return 1
    gid = goal["id"]  # type: ignore[index]
    print(f"goal {gid}: {goal['status']}")  # type: ignore[index]

    from websockets.sync.client import connect

    counts: dict[str, int] = {}
    status, t0, last_poll = "active", time.monotonic(), 0.0
    with connect(url.replace("http", "ws", 1) + "/telemetry", open_timeout=10) as ws:
        while time.monotonic() - t0 < a.timeout and status in ("pending", "planning", "active"):
            try:
                rec = json.loads(ws.recv(timeout=0.5))
                counts[rec["topic"]] = counts.get(rec["topic"], 0) + 1
                if rec["topic"] == "ctrl.telemetry" and counts[rec["topic"]] % 25 == 1:
                    b = rec["body"]
                    print(f"  t={time.monotonic() - t0:5.1f} s  x={[round(v, 2) for v in b['x'][:3]]}  "
                          f"{math.dist(b['x'][:3], a.goal):.2f} m to go  h_s={b.get('h_s')}")
            except TimeoutError:
                pass
            if time.monotonic() - last_poll > 0.5:
                last_poll = time.monotonic()
                status = call(url, "GET", f"/goals/{gid}")[1]["status"]  # type: ignore[index]
    print(f"goal {gid}: {status} after {time.monotonic() - t0:.1f} s; WebSocket records: {counts}")
    return 0 if status == "reached" else 1


if __name__ == "__main__":
    sys.exit(main())
