"""The supervisor's child processes: one record per service (`Child`: its process, state, counters,
warm spare and log), what follows its exit (`after_exit`: the restart policy and backoff, or a
configuration error), the tail of its log, and the ordered stop of a group of them.

`stop_children`: SIGINT to each, SIGTERM after `grace_s`, SIGKILL 2 s later (deploy/supervisor.py
stops the services first, then the router or routers). `log_tail`: the last lines of a child's
log since its last start (printed with a configuration error, EXIT_CONFIG).
"""

from __future__ import annotations

import logging
import signal
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

from deploy.records import ServiceSpec
from shared.osutil import EXIT_CONFIG

CONFIG_ERROR_LINES = 12  # log lines printed with a configuration error (EXIT_CONFIG: never restarted)

log = logging.getLogger("splatpilot.supervisor")


@dataclass
class Child:
    spec: ServiceSpec
    popen: subprocess.Popen | None = None
    log_fh: BinaryIO | None = None
    state: str = "pending"  # pending starting alive backoff exited failed stopped
    starts: int = 0
    failures: int = 0  # consecutive, for the backoff and max_restarts
    token: bool = False
    started_at: float = 0.0
    alive_since: float | None = None
    lost_since: float | None = None
    next_start: float = 0.0
    kill_at: float | None = None  # escalate to SIGKILL at this time
    kill_reason: str | None = None
    last_rc: int | None = None
    stalls: int = 0
    spare: subprocess.Popen | None = None  # a warm spare waiting for "go" on its stdin (spec.spare)
    env: dict[str, str] = field(default_factory=dict)  # the environment of its last start (and its spare's)
    log_offset: int = 0  # where its log stood at its last start (a ready line is looked for after it)
    read_to: int = 0  # a watchdog's log: read up to here for verdicts

    @property
    def running(self) -> bool:
        return self.popen is not None and self.popen.poll() is None


def log_tail(log_dir: Path, name: str, n: int = CONFIG_ERROR_LINES) -> list[str]:
    """The last n lines of <name>.log since its last start (the supervisor's own start line left out)."""
    try:
        lines = (log_dir / f"{name}.log").read_text(errors="replace").splitlines()
    except OSError:
        return []
    starts = [i for i, line in enumerate(lines) if line.startswith("--- supervisor: start #")]
    lines = lines[starts[-1] + 1:] if starts else lines
    return lines[-n:]


def after_exit(c: Child, now: float, rc: int, log_dir: Path) -> bool:
    """A child's process exited with rc: its next state by its restart policy (backoff: restarted at
    c.next_start; failed: max_restarts in a row; exited: not wanted). True for a configuration error
    (EXIT_CONFIG, not from a kill): never restarted, its log's tail logged."""
    spec = c.spec
    c.last_rc, c.token = rc, False
    was_alive_for = now - c.alive_since if c.alive_since is not None else 0.0
    if rc == EXIT_CONFIG and not c.kill_reason:
        c.state = "config_error"
        tail = log_tail(log_dir, spec.name)
        log.error("supervisor: %s exited with a configuration error (rc=%d): not restarted; the last lines of "
                  "%s:\n%s", spec.name, rc, log_dir / f"{spec.name}.log",
                  "\n".join(f"  | {line}" for line in tail) or "  | (empty)")
        return True
    if c.kill_reason:
        what = f"killed ({c.kill_reason}) rc={rc}"
    elif rc == 0:
        what = "exited rc=0"
    else:
        what = f"crashed rc={rc}"
    log.warning("supervisor: %s %s after %.1f s", spec.name, what, now - c.started_at)
    failed = rc != 0 or c.kill_reason is not None
    c.failures = 0 if was_alive_for >= spec.backoff.max_s else c.failures
    wants = spec.restart == "always" or (spec.restart == "on-failure" and failed)
    if not wants:
        c.state = "exited"
        log.info("supervisor: %s not restarted (policy %s)", spec.name, spec.restart)
        return False
    c.failures += 1
    if c.failures > spec.max_restarts:
        c.state = "failed"
        log.error("supervisor: %s gave up after %d restarts in a row", spec.name, spec.max_restarts)
        return False
    delay = spec.backoff.restart_delay(c.failures, was_alive_for)
    c.state, c.next_start = "backoff", now + delay
    log.info("supervisor: restarting %s in %.2f s (restart %d/%d)", spec.name, delay, c.failures,
             spec.max_restarts)
    return False


def stop_children(children: list[Child], grace_s: float) -> None:
    """SIGINT to each running child; SIGTERM to those left after grace_s, SIGKILL 2 s later."""
    running = [c for c in children if c.running]
    for c in running:
        c.popen.send_signal(signal.SIGINT)  # type: ignore[union-attr]
    for sig, grace in ((signal.SIGTERM, grace_s), (signal.SIGKILL, 2.0), (None, 5.0)):
        deadline = time.monotonic() + grace
        for c in running:
            try:
                c.popen.wait(max(deadline - time.monotonic(), 0.0))  # type: ignore[union-attr]
            except subprocess.TimeoutExpired:
                pass
        running = [c for c in running if c.running]
        if not running or sig is None:
            break
        for c in running:
            log.warning("supervisor: %s did not stop; sending %s", c.spec.name, sig.name)
            c.popen.send_signal(sig)  # type: ignore[union-attr]
    for c in children:
        if c.popen is not None:
            rc = c.popen.poll()
            c.last_rc = rc
            c.state, c.token = "stopped", False
            log.info("supervisor: %s stopped rc=%s", c.spec.name, rc)
