"""Stall verdicts from heartbeats: pure logic, no Zenoh, no processes.

Every service publishes a heartbeat `health/<name>` with its loop counters (ServiceNode:
`sent` per key, `pid`). A `StallWatch` is fed `(arrival time, heartbeat body)` and asked, per
service it judges, `verdict(name, pid, rule, alive_since, now)`: the reason it counts as
stalled, or None. The one robot's supervisor (deploy/supervisor.py), the fleet's per-host
watchdog (deploy/watchdog.py) and the gateway's health panel all use it; what they do with a
verdict (SIGKILL and restart; or, the gateway, only show it) is theirs.

A service with a `StallRule` is stalled when

- no heartbeat of its process has arrived for `after_s` while the others' arrive (SIGSTOPped,
  or its interpreter blocked); before its first output since a start the deadline is `startup_s`;
- its `output` key has not grown for `after_s` while its `input` key still arrives (another
  service's heartbeat shows it published since the last output: a handler stuck), or, without
  an input, at all. No input arriving is idle, not stalled (a partition, a paused sender).

No verdict while no heartbeat arrives from anyone (the bus is down) nor for BUS_RETURN_GRACE_S
after it is back (clients reconnect one by one); for `warmup_s` after a service is alive the
deadline is at least WARMUP_AFTER_S. Keys are opaque strings: the supervisor's are relative to
its robot, the watchdog's are full key expressions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

BUS_GAP_S = 0.5  # no heartbeat from anyone for this long: the bus (router) was down
BUS_RETURN_GRACE_S = 3.0  # no stall verdicts for this long after it is back (clients reconnect one by one)
INPUT_RUN_GAP_S = 0.5  # an input not grown for this long has paused; its next growth starts a run
WARMUP_AFTER_S = 3.0  # the stall deadline while a service warms up (imports, first kernels, a busy host)


@dataclass(frozen=True)
class StallRule:
    """When a running service counts as stalled (see the module docstring)."""

    after_s: float
    input: str | None = None  # a key it subscribes to: "inputs arriving" = someone's sent count grows
    output: str | None = None  # a key it publishes: its own sent count must grow
    startup_s: float = 30.0  # the deadline before its first output after a start
    warmup_s: float = 5.0  # for this long after it is alive, after_s is at least WARMUP_AFTER_S


@dataclass
class Track:
    """What the heartbeats of one process of a service showed."""

    pid: Any
    since: float  # its first heartbeat
    hb_at: float | None = None  # its last heartbeat
    hb_sent: dict[str, float] = field(default_factory=dict)  # its sent counters in that heartbeat
    out_at: float | None = None  # when its stall output last grew


class StallWatch:
    """Heartbeats in, stall verdicts out. `ignore`: (name, pid) of the watcher's own heartbeat."""

    def __init__(self, ignore: tuple[str, Any] | None = None) -> None:
        self.ignore = ignore
        self.tracks: dict[str, Track] = {}  # service -> the process it is judged by
        self.key_at: dict[str, float] = {}  # key -> when some service's sent count of it last grew
        self.key_run: dict[str, float] = {}  # key -> when its current run of growth began
        self.any_hb_at: dict[str, float] = {}  # service -> its last heartbeat (any process)
        self.bus_at = -math.inf  # the last heartbeat of anyone
        self.bus_since = -math.inf  # when heartbeats came back after a silence of BUS_GAP_S (a router restart)

    def heartbeat(self, at: float, body: dict[str, Any], pid: Any, output: str | None = None) -> None:
        """One heartbeat that arrived at `at`. `pid`: the process the service of `body` is judged
        by (None: none); a heartbeat of another process (a tool, an old incarnation) only adds
        the keys it published. `output`: that service's stall output key, if any."""
        name = str(body.get("service"))
        if self.ignore is not None and (name, body.get("pid")) == self.ignore:
            return  # the watcher's own heartbeat comes back through its own session, router or not
        self.any_hb_at[name] = at
        if at - self.bus_at > BUS_GAP_S:
            self.bus_since = at  # the bus is back: the services reconnect one by one
        self.bus_at = max(self.bus_at, at)
        sent = body.get("sent") or {}
        if pid is None or body.get("pid") != pid:
            for key in sent:
                self.key_at.setdefault(key, at)
            return
        tr = self.tracks.get(name)
        if tr is None or tr.pid != pid:
            tr = self.tracks[name] = Track(pid, since=at)  # a new process: nothing seen of it yet
        for key, n in sent.items():
            if n != tr.hb_sent.get(key, 0):
                if at - self.key_at.get(key, -math.inf) > INPUT_RUN_GAP_S:
                    self.key_run[key] = at  # it resumes after a pause: inputs arrive from now
                self.key_at[key] = at
                if key == output:
                    tr.out_at = at
        tr.hb_sent = dict(sent)
        tr.hb_at = at

    def track(self, name: str, pid: Any) -> Track:
        """What the heartbeats of process `pid` of `name` showed (an empty track when none came)."""
        tr = self.tracks.get(name)
        return tr if tr is not None and tr.pid == pid else Track(pid, since=math.inf)

    def verdict(self, name: str, pid: Any, rule: StallRule, alive_since: float, now: float) -> str | None:
        """Why process `pid` of `name`, alive since `alive_since`, is stalled under `rule`; None if it is not."""
        if now - self.bus_at > BUS_GAP_S or now - self.bus_since < BUS_RETURN_GRACE_S:
            return None  # no heartbeat from anyone (the router is down), or the bus just came back and not
            # every service has reconnected yet
        tr = self.track(name, pid)
        after = rule.after_s if now - alive_since > rule.warmup_s else max(rule.after_s, WARMUP_AFTER_S)
        others = [t for n, t in self.any_hb_at.items() if n != name]
        bus_up = bool(others) and now - max(others) < min(after, 0.5)  # the others' heartbeats arrive
        hb_deadline = after if rule.output is None or tr.out_at is not None else rule.startup_s  # (first kernels)
        if tr.hb_at is not None and now - tr.hb_at > hb_deadline and bus_up:
            return f"no heartbeat for {now - tr.hb_at:.2f} s"
        if tr.hb_at is None:
            if now - alive_since > rule.startup_s and bus_up:
                return f"no heartbeat {rule.startup_s:.1f} s after it was alive"
            return None
        if rule.output is None:
            return None
        deadline = after if tr.out_at is not None else rule.startup_s
        last_out = tr.out_at if tr.out_at is not None else alive_since
        if now - last_out <= deadline:
            return None
        if rule.input is not None:
            t_in = self.key_at.get(rule.input)
            if t_in is None or t_in <= last_out or now - t_in > after:
                return None  # no input arrived since its last output: idle, not stalled
            if now - self.key_run.get(rule.input, last_out) <= deadline:
                return None  # the input resumed after a pause less than the deadline ago (its sender's
                # heartbeat can arrive up to one period before the one that shows the answer)
            return f"{rule.input} arriving but no {rule.output} for {now - last_out:.2f} s"
        return f"no {rule.output} for {now - last_out:.2f} s"
