"""Shared test helpers for tests that start real processes.

- `wait_until(predicate, timeout, what)`: poll a condition until it holds or the
  deadline passes (then fail with `what`); never a bare sleep to wait for a peer.
- `Proc` / `start_process(...)`: a subprocess with its stdout+stderr in a log file,
  stopped with SIGINT (then SIGKILL) when the context ends; `wait_for_log` waits for
  a line to appear.
- `router(tmp_path)`: a real `python -m services.router` on a free loopback port, with
  usrpwd authentication on (credentials in <tmp_path>/zenoh-auth, one per service of
  shared.wire.acl.TABLE plus "tester", the identity of any other session name);
  `acl=True` also enforces the generated access control (no "tester" then). While it
  runs, SPLATPILOT_ZENOH_CREDENTIALS points this process and `child_env()`'s children at
  the credentials file, so every ServiceNode authenticates as its own name.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TypeVar

from shared.osutil import free_port

ROOT = Path(__file__).resolve().parents[1]
T = TypeVar("T")


def wait_until(predicate: Callable[[], T], timeout: float = 10.0, what: str = "condition", interval: float = 0.01) -> T:
    """Return the first truthy value of `predicate()`; fail after `timeout` seconds."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:.1f} s waiting for {what}")
        time.sleep(interval)  # polling interval of a condition with a deadline


_CREDENTIALS: list[str] = []  # the credentials files of the routers running now (innermost last)


def child_env(**extra: str) -> dict[str, str]:
    # (SPLATPILOT_DATA is kept: where the data files are, shared.maps.data, not a setting of a service)
    env = {k: v for k, v in os.environ.items() if not k.startswith("SPLATPILOT_") or k == "SPLATPILOT_DATA"}
    if _CREDENTIALS:
        env["SPLATPILOT_ZENOH_CREDENTIALS"] = _CREDENTIALS[-1]
    env["PYTHONUNBUFFERED"] = "1"
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.update(extra)
    return env


class Proc:
    """A child process whose output goes to `log_path`."""

    def __init__(self, args: list[str], log_path: Path, env: dict[str, str] | None = None) -> None:
        self.args = args
        self.log_path = Path(log_path)
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = open(self.log_path, "wb")
        self.popen = subprocess.Popen(
            args, cwd=ROOT, env=env if env is not None else child_env(),
            stdout=self._log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
        )

    @property
    def pid(self) -> int:
        return self.popen.pid

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def wait_for_log(self, text: str, timeout: float = 15.0) -> str:
        def seen() -> str | None:
            if self.popen.poll() is not None and text not in self.log():
                raise AssertionError(f"{self.args} exited rc={self.popen.returncode} before {text!r}:\n{self.log()}")
            return self.log() if text in self.log() else None

        return wait_until(seen, timeout, f"{text!r} in {self.log_path.name}")

    def stop(self, sig: int = signal.SIGINT, grace: float = 10.0) -> int:
        if self.popen.poll() is None:
            self.popen.send_signal(sig)
            try:
                self.popen.wait(grace)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait(5)
        self._log.close()
        return self.popen.returncode

    def __enter__(self) -> Proc:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def start_process(args: list[str], log_path: Path, env: dict[str, str] | None = None) -> Proc:
    return Proc(args, log_path, env)


def python_module(module: str, *args: str) -> list[str]:
    return [sys.executable, "-m", module, *args]


@contextlib.contextmanager
def ws_records(url: str) -> Iterator[list[dict]]:
    """Connect a WebSocket to `url`; while the block runs a thread appends its JSON records
    to the list it yields."""
    import json

    from websockets.sync.client import connect

    records: list[dict] = []
    stop = threading.Event()
    with connect(url, open_timeout=5) as ws:
        def reader() -> None:
            while not stop.is_set():
                try:
                    records.append(json.loads(ws.recv(timeout=0.1)))
                except TimeoutError:
                    continue
                except Exception:
                    return

        t = threading.Thread(target=reader, daemon=True)
        t.start()
        try:
            yield records
        finally:
            stop.set()
            t.join(2)


TEST_USERS = ("tester", "intruder")  # extra identities of the test credentials (not in the ACL table)


@contextlib.contextmanager
def router(log_dir: Path, robot: str = "r0", *, auth: bool = True, acl: bool = False) -> Iterator[str]:
    """A real Zenoh router process on a free loopback port; yields its endpoint.

    auth: sessions must authenticate (see the module docstring); acl: and the generated
    access control of shared.wire.acl.TABLE is enforced (default deny)."""
    from shared.wire.acl import TABLE, write_auth_dir
    from shared.wire.keys import Keys

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    args = ["--listen", endpoint, "--robot", robot]
    cred_file = None
    if auth:
        auth_dir = Path(log_dir) / "zenoh-auth"
        write_auth_dir(auth_dir, [*TABLE, *TEST_USERS], Keys(robot), acl=acl, default=None if acl else "tester")
        args += ["--auth-dir", str(auth_dir)]
        cred_file = str(auth_dir / "credentials.json")
    with start_process(python_module("services.router", *args), Path(log_dir) / "router.log") as proc:
        proc.wait_for_log("router: listening")
        if cred_file is None:
            yield endpoint
            return
        previous = os.environ.get("SPLATPILOT_ZENOH_CREDENTIALS")
        os.environ["SPLATPILOT_ZENOH_CREDENTIALS"] = cred_file
        _CREDENTIALS.append(cred_file)
        try:
            yield endpoint
        finally:
            _CREDENTIALS.remove(cred_file)
            if previous is None:
                os.environ.pop("SPLATPILOT_ZENOH_CREDENTIALS", None)
            else:
                os.environ["SPLATPILOT_ZENOH_CREDENTIALS"] = previous
