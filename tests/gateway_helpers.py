"""A real gateway process for the tests (tests/services/test_gateway*.py, test_recorder.py).

    start_gateway(log_dir, endpoint, *extra)  python -m services.gateway on a free port,
                                              connected to `endpoint`; waits for /health
    Gw                                        its process, port and an httpx client
    TOKEN, AUTH                               the bearer token it is started with (and its header)
"""

from __future__ import annotations

from pathlib import Path

import httpx

from shared.osutil import free_port
from tests.helpers_proc import Proc, child_env, python_module, start_process, wait_until

TOKEN = "test-token-123"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


class Gw:
    def __init__(self, proc: Proc, port: int, endpoint: str) -> None:
        self.proc, self.port, self.endpoint = proc, port, endpoint
        self.url = f"http://127.0.0.1:{port}"
        self.http = httpx.Client(base_url=self.url, timeout=10)


def start_gateway(log_dir: Path, endpoint: str, *extra: str, token: str | None = TOKEN, name: str = "gateway") -> Gw:
    port = free_port()
    args = ["--port", str(port), "--zenoh-connect", endpoint, "--robot", "r0", "--request-timeout", "0.5", *extra]
    if token is not None:
        args += [f"--token={token}"]  # (a token may begin with "-")
    proc = start_process(python_module("services.gateway", *args), log_dir / f"{name}.log", env=child_env())
    proc.wait_for_log("gateway: listening on", timeout=20)
    gw = Gw(proc, port, endpoint)
    wait_until(lambda: gw.http.get("/health").status_code == 200, 10, "gateway /health")
    return gw
