"""The fleet's stall watchdog: one per host (the supervisor starts it for a graph with hosts), in that
host's namespace, a Zenoh client of that host's router as `<host>.watchdog`.

    python -m deploy.watchdog --connect tcp/10.231.0.11:7447 --rules runs/fleet/watchdog.h1.json

It follows the heartbeats `<prefix>/<root>/health/*` of the roots the rules file names (its
host's robots; on the site host also the site and every robot: the robots' states are the site
services' inputs) and applies shared/wire/stall.py's StallWatch to the services of its host, each
judged by the process whose heartbeats it hears (alive since its first one). A verdict is one
line on stdout, once per process:

    watchdog: stalled <service> pid=<pid>: <reason>

The supervisor reads it from this watchdog's log and SIGKILLs that pid if it is still the process
it started (PIDs are global across network namespaces), then restarts it. The watchdog itself kills nothing.

Heartbeats are qualified for the fleet: service `controller` of root r0 is `r0.controller` (the
fleet's name), a site service keeps its name; the keys of its counters become full key
expressions, plus `<prefix>/*/<rel>`: the sum over the robots. A robot service's stall keys are
its robot's, a site service's are those sums (it answers every robot).

Rules file (JSON, written by the supervisor, deploy/hosts.py): {"prefix", "site", "host", "roots": [root, ...],
"services": {name: {"robot": root, "stall": {input?, output?, after_s, startup_s?}}}}.
"""

from __future__ import annotations

import argparse
import json
import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from services.common import ConfigError, run
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode, stop_on_signals
from shared.wire.stall import StallRule, StallWatch

log = logging.getLogger("splatpilot.watchdog")

TICK_S = 0.05  # how often verdicts are asked for (a heartbeat is every 0.1 s)
UNHEARD_WARN_S = 30.0  # a service of its host still unheard this long after the start: say so (an ACL, a root missing)
RULE_FIELDS = ("input", "output", "after_s", "startup_s")


class RulesError(ValueError):
    """The rules file is unusable (a configuration error: exit 78, not restarted)."""


def fleet_name(root: str, service: str, site: str) -> str:
    """The fleet's name of a service heard on `<prefix>/<root>/health/<service>`."""
    return service if root == site else f"{root}.{service}"


def qualify(body: dict[str, Any], root: str, prefix: str, site: str) -> dict[str, Any]:
    """A heartbeat of root `root` as the watchdog's StallWatch takes it: the fleet's service name,
    sent counters by full key expression plus `<prefix>/*/<rel>` summed over the roots."""
    head = f"{prefix}/"
    sent: dict[str, float] = {}
    for key, n in (body.get("sent") or {}).items():
        full = key if key.startswith(head) else f"{prefix}/{root}/{key}"
        sent[full] = n
        rel = full[len(head):].partition("/")[2]
        total = f"{prefix}/*/{rel}"
        sent[total] = sent.get(total, 0) + n
    return {**body, "service": fleet_name(root, str(body.get("service")), site), "sent": sent}


def resolve_rule(robot: str, stall: dict[str, Any], prefix: str, site: str, where: str) -> StallRule:
    """A fleet service's `stall` table as a StallRule on full keys (a site service's: the sums)."""
    if not isinstance(stall, dict) or sorted(set(stall) - set(RULE_FIELDS)):
        raise RulesError(f"{where}: stall must be a table of {', '.join(RULE_FIELDS)}, got {stall!r}")
    root = "*" if robot == site else robot

    def key(k: Any) -> str | None:
        if k is None:
            return None
        if not isinstance(k, str) or not k:
            raise RulesError(f"{where}: stall key {k!r} must be a relative key")
        return f"{prefix}/{root}/{k}"

    try:
        after, startup = float(stall["after_s"]), float(stall.get("startup_s", 30.0))
    except (KeyError, TypeError, ValueError) as e:
        raise RulesError(f"{where}: stall needs after_s (and startup_s) as numbers: {e}") from e
    if not (after > 0 and startup > 0):
        raise RulesError(f"{where}: after_s and startup_s must be > 0")
    return StallRule(after_s=after, input=key(stall.get("input")), output=key(stall.get("output")),
                     startup_s=startup)


def pid_running(pid: Any) -> bool:
    """Whether `pid` is a live process (stopped counts; a zombie or none does not)."""
    if not isinstance(pid, int) or pid <= 0:
        return False
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rpartition(")")[2].split()[:1] != ["Z"]


@dataclass
class Watchdog:
    """The rules of one host and a StallWatch; Zenoh-free (main() feeds it)."""

    prefix: str
    site: str
    rules: dict[str, StallRule]  # fleet service name -> its rule (the services of this host)
    roots: list[str] = field(default_factory=list)  # the roots whose heartbeats it hears
    watch: StallWatch = field(default_factory=StallWatch)
    reported: dict[str, Any] = field(default_factory=dict)  # service -> the pid last reported stalled

    @classmethod
    def from_file(cls, path: str | Path) -> Watchdog:
        try:
            spec = json.loads(Path(path).read_text())
            prefix, site, services = str(spec["prefix"]), str(spec["site"]), spec["services"]
            rules = {str(name): resolve_rule(str(s["robot"]), s["stall"], prefix, site, f"{path}: {name}")
                     for name, s in services.items()}
            roots = [str(r) for r in spec["roots"]]
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
            raise RulesError(f"watchdog rules {path}: {e}") from e
        return cls(prefix, site, rules, roots)

    def heartbeat(self, at: float, root: str, body: dict[str, Any]) -> None:
        """A heartbeat heard on root `root` at `at`: its process is the one its service is judged by."""
        b = qualify(body, root, self.prefix, self.site)
        rule = self.rules.get(b["service"])
        self.watch.heartbeat(at, b, b.get("pid"), rule.output if rule is not None else None)

    def unheard(self) -> list[str]:
        """The services of this host whose heartbeats it has not heard (it cannot judge them)."""
        return sorted(n for n in self.rules if n not in self.watch.tracks)

    def verdicts(self, now: float) -> list[tuple[str, int, str]]:
        """(service, pid, reason) for each process of this host newly found stalled."""
        out = []
        for name, rule in self.rules.items():
            tr = self.watch.tracks.get(name)
            if tr is None or self.reported.get(name) == tr.pid:
                continue  # nothing heard yet (its start is the supervisor's), or already reported
            reason = self.watch.verdict(name, tr.pid, rule, tr.since, now)
            if reason is not None and pid_running(tr.pid):  # (/proc read only for a verdict: 20 Hz x services)
                self.reported[name] = tr.pid
                out.append((name, int(tr.pid), reason))
        return out


def main(connect: list[str], rules_path: str, host: str, stop: threading.Event | None = None) -> int:
    stop = stop_on_signals(stop)
    try:
        dog = Watchdog.from_file(rules_path)
    except RulesError as e:
        raise ConfigError(str(e)) from e
    beats: queue.Queue[tuple[float, str, dict[str, Any]]] = queue.Queue()
    with ServiceNode("watchdog", Keys(host, dog.prefix), zenoh_config(connect=connect), logger=log) as node:
        def hear(root: str) -> Callable[[dict[str, Any]], None]:
            return lambda body: beats.put((time.monotonic(), root, body))  # on Zenoh's thread: queued

        for root in dog.roots:
            node.subscribe(Keys(root, dog.prefix).health_all, "health", hear(root), count=False)
        print(f"watchdog: ready (host {host}, judging {', '.join(sorted(dog.rules)) or 'nothing'}; "
              f"heartbeats of {', '.join(dog.roots)})", flush=True)
        warn_at: float | None = time.monotonic() + UNHEARD_WARN_S
        while not stop.wait(TICK_S):
            while True:
                try:
                    at, root, body = beats.get_nowait()
                except queue.Empty:
                    break
                dog.heartbeat(at, root, body)
            now = time.monotonic()
            for name, pid, reason in dog.verdicts(now):
                print(f"watchdog: stalled {name} pid={pid}: {reason}", flush=True)
            if warn_at is not None and now > warn_at:
                warn_at = None
                if dog.unheard():
                    log.warning("watchdog: no heartbeat heard from %s: not judged", ", ".join(dog.unheard()))
    return 0


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m deploy.watchdog", description="The fleet's per-host stall watchdog.")
    ap.add_argument("--connect", required=True, help="this host's router, e.g. tcp/10.231.0.11:7447")
    ap.add_argument("--rules", required=True, help="the rules file the supervisor writes (watchdog.<host>.json)")
    ap.add_argument("--host", required=True, help="this host's name (its bus identity is <host>.watchdog)")
    return ap.parse_args(argv)


if __name__ == "__main__":
    run(lambda a: main([e.strip() for e in a.connect.split(",") if e.strip()], a.rules, a.host), parse_args)
