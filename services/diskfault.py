"""A service's own file writes on a disk that can fail (issue 33, item 2): full (ENOSPC),
read-only (EROFS), I/O errors (EIO). A write that fails never stops the service (the control
loop above all): the service catches OSError, stops writing, logs once and reports
"degraded: disk" in its heartbeat (`node.degraded["disk"] = fault.reason`, shown per service on
the gateway's GET /health) until a later write succeeds.

    fault = DiskFault("simulator state file /run/x.state", log)
    if fault.may_try():          # False for retry_s after a failure: no write storm on a full disk
        try:
            write()
        except OSError as e:
            fault.failed(e)      # logged once, until it recovers
        else:
            fault.ok()           # logged once when it recovers

Imports nothing of the project: any service may use it.
"""

from __future__ import annotations

import errno
import logging
import threading
import time

RETRY_S = 10.0  # after a failed write, the next attempt waits this long


class DiskFault:
    """The state of one kind of write of a service (thread-safe): `reason` is None while the
    writes succeed, else what failed ("<what>: ENOSPC: No space left on device")."""

    def __init__(self, what: str, logger: logging.Logger, retry_s: float = RETRY_S) -> None:
        self.what = what
        self.log = logger
        self.retry_s = retry_s
        self.reason: str | None = None
        self.failures = 0  # failed writes since start
        self._next_try = 0.0
        self._lock = threading.Lock()

    def may_try(self, now: float | None = None) -> bool:
        """Whether a write should be tried now (always while healthy; once per retry_s after a fault)."""
        with self._lock:
            return self.reason is None or (time.monotonic() if now is None else now) >= self._next_try

    def failed(self, e: OSError) -> None:
        code = errno.errorcode.get(e.errno or 0, "OSError")
        with self._lock:
            first = self.reason is None
            self.reason = f"{self.what}: {code}: {e.strerror or e}"
            self.failures += 1
            self._next_try = time.monotonic() + self.retry_s
        if first:
            try:
                self.log.error("%s; writes stopped (degraded: disk), tried again every %g s",
                               self.reason, self.retry_s)
            except Exception:  # a log on the same full disk: the service goes on regardless
                pass

    def ok(self) -> None:
        with self._lock:
            was, self.reason = self.reason, None
        if was is not None:
            try:
                self.log.warning("%s: writes again (was %s)", self.what, was)
            except Exception:
                pass
