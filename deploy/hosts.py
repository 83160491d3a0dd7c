"""What the supervisor does for a graph with hosts (a fleet graph, deploy/fleet.py), besides what it
does for every graph: the run's files, the namespaces, the links and the watchdogs' verdicts.

- `Hosts.prepare`: the namespaces of deploy/netns.sh (when [fleet] netns names them; removed
  again by `teardown`), each router's config (zenoh-router.<host>.json5: a short lease and a
  fresh Zenoh id, deploy/fleet_bus.py), the fleet's credentials and ACL (auth = "acl":
  deploy/fleet_bus.py's write_fleet_auth, in place of deploy/credentials.py's acl_table), each
  host's watchdog rules (watchdog.<host>.json, deploy/watchdog.py) and a fresh start for the
  state that a restart resumes (`*.simulator.state`, `*.controller` in the log dir).
- `Hosts.cut` / `join`: that host's link down / up (a partition; namespace hosts only).
- `log_since` / `verdicts`: a process's log since its start (its ready line), and the stall
  verdicts a watchdog printed (`watchdog: stalled <service> pid=<pid>: <reason>`), which the
  supervisor acts on (SIGKILL, then its restart policy).
- `netns_check`: whether namespaces can be made here (else why not).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

from deploy.fleet_bus import ROUTER_LEASE_MS, new_zid, router_config, watchdog_roots, write_fleet_auth
from deploy.records import ROOT, Graph

NETNS_SH = ROOT / "deploy" / "netns.sh"
STALL_LINE = "watchdog: stalled "  # a watchdog's verdict: "watchdog: stalled <service> pid=<pid>: <reason>"


def netns_check() -> str | None:
    """None when deploy/netns.sh can create namespaces here, else why not."""
    if sys.platform != "linux":
        return f"network namespaces need Linux (this is {sys.platform})"
    try:
        r = subprocess.run(["bash", str(NETNS_SH), "check"], capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired) as e:
        return f"deploy/netns.sh check failed: {e}"
    return None if r.returncode == 0 else (r.stdout.strip() or r.stderr.strip() or "netns.sh check failed")


def log_since(path: Path, offset: int) -> str:
    """The text of a log file from byte `offset` ('' if there is none)."""
    try:
        with open(path, "rb") as fh:
            fh.seek(offset)
            return fh.read().decode(errors="replace")
    except OSError:
        return ""


def verdicts(text: str) -> list[tuple[str, int, str]]:
    """(service, pid, reason) of every whole verdict line in a watchdog's output."""
    out = []
    for line in text.splitlines():
        line = line.strip()
        if not line.startswith(STALL_LINE):
            continue
        head, _, reason = line[len(STALL_LINE):].partition(": ")
        name, _, pid = head.partition(" pid=")
        if pid.isdigit():
            out.append((name, int(pid), reason))
    return out


class Hosts:
    """The hosts of one run: their files, namespaces and links."""

    def __init__(self, graph: Graph, log_dir: Path) -> None:
        self.graph = graph
        self.log_dir = log_dir
        self.netns = str(graph.fleet.get("netns", ""))  # deploy/netns.sh's NAME ('': none made here)
        self.made = False

    @property
    def endpoints(self) -> dict[str, str]:
        return {h.name: h.endpoint for h in self.graph.hosts}

    def prepare(self) -> dict[str, str]:
        """The run's files (and namespaces); returns {username: password} (auth = "acl"), else {}."""
        if self.netns:
            n = str(len(self.graph.hosts))
            subprocess.run(["bash", str(NETNS_SH), "down", n, self.netns], check=False, capture_output=True)
            subprocess.run(["bash", str(NETNS_SH), "up", n, self.netns], check=True, capture_output=True)
            self.made = True
        zids = {h.name: new_zid() for h in self.graph.hosts}
        for h in self.graph.hosts:
            (self.log_dir / f"zenoh-router.{h.name}.json5").write_text(router_config(ROUTER_LEASE_MS, zids[h.name]))
        users: dict[str, str] = {}
        if self.graph.auth_dir is not None:  # fresh per run; every router reads the one directory (one machine)
            users = write_fleet_auth(self.graph.data, self.graph.auth_dir, zids)
        running = {s.name for s in self.graph.services}
        for h in self.graph.hosts:
            spec: dict[str, Any] = {
                "prefix": self.graph.prefix, "site": self.graph.fleet["site"], "host": h.name,
                "roots": watchdog_roots(self.graph.data, h.name),
                "services": {s["name"]: {"robot": s["robot"], "stall": s["stall"]} for s in self.graph.data["service"]
                             if s["host"] == h.name and s.get("stall") and s["name"] in running}}
            (self.log_dir / f"watchdog.{h.name}.json").write_text(json.dumps(spec, indent=1))
        for stale in [*self.log_dir.glob("*.simulator.state"), *self.log_dir.glob("*.controller")]:
            # what an earlier run in this directory left: a restart resumes, a new run starts fresh
            shutil.rmtree(stale) if stale.is_dir() else stale.unlink()
        return users

    def link(self, host: str, up: bool) -> None:
        """ip link set down/up the host's link (namespace hosts only)."""
        h = next(h for h in self.graph.hosts if h.name == host)
        if not h.netns:
            raise RuntimeError("cut/join need namespace hosts (deploy.fleet write --netns NAME)")
        subprocess.run(["ip", "-n", h.netns, "link", "set", "eth0", "up" if up else "down"], check=True)

    def teardown(self) -> None:
        if self.made:
            subprocess.run(["bash", str(NETNS_SH), "down", str(len(self.graph.hosts)), self.netns],
                           check=False, capture_output=True)
            self.made = False
