"""The loop's services as Zenoh peers (graph [zenoh] peers, docs/design/loop.md): simulator, safety
and controller link to each other directly, so the loop does not cross the router.

Shown by what only a direct link can do: with the router SIGSTOPped for 2 s the peer loop
keeps answering every state with filtered (non-brake) commands, while the all-client loop
stops (the robot brakes on stale commands). And a peer lets no one else link to it: a
session without credentials, or with the operator's (valid at the router), is refused at
its port.
"""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import pytest
import zenoh

from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode
from tests.graph_helpers import running_graph
from tests.helpers_proc import wait_until

LOOP = "map_store,safety,simulator,controller"
PEERS = "simulator,safety,controller"
RATE_HZ = 50
SETS = ("scene=tiny", "start=-0.6,-0.6,0.6", "model=double_integrator", f"rate_hz={RATE_HZ}")


def _operator(g: dict) -> ServiceNode:
    creds = json.loads((g["log_dir"] / "zenoh-auth" / "operator.json").read_text())
    cfg = zenoh_config(connect=[g["router"]])
    cfg.insert_json5("transport/auth/usrpwd", json.dumps({"user": "operator", "password": creds["users"]["operator"]}))
    return ServiceNode("test_peers", Keys("r0"), cfg)


def _pids(g: dict) -> dict[str, int]:
    state = json.loads((g["log_dir"] / "supervisor.state.json").read_text())
    return {name: int(svc["pid"]) for name, svc in state["services"].items() if svc.get("pid")}


def _status(node: ServiceNode) -> dict:
    got = wait_until(lambda: node.get(node.keys.sim_status, "sim.status", {"op": "status"}, timeout=2.0), 20,
                     "a sim/status reply")
    assert got[0]["ok"], got
    return got[0]


def _tcp_sockets(pid: int) -> list[tuple[int, int, str]]:
    """(local port, remote port, state hex) of the IPv4 TCP sockets `pid` holds."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    out = []
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        f = line.split()
        if f[9] in inodes:
            out.append((int(f[1].split(":")[1], 16), int(f[2].split(":")[1], 16), f[3]))
    return out


def _linked(pid_a: int, pid_b: int) -> bool:
    """A direct established TCP link between two processes (either side may have dialled)."""
    a, b = _tcp_sockets(pid_a), _tcp_sockets(pid_b)
    listen_a = {lp for lp, _, st in a if st == "0A"}
    listen_b = {lp for lp, _, st in b if st == "0A"}
    return any(st == "01" and rp in listen_b for _, rp, st in a) or any(
        st == "01" and rp in listen_a for _, rp, st in b)


def _unix_accepted(pid: int) -> int:
    """How many connected unix sockets `pid` holds on a listener path of its own (*.sock): the links
    it accepted on its unix-socket listener (a loop peer under the ACL, shared.wire.acl)."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    return sum(1 for line in Path("/proc/net/unix").read_text().splitlines()[1:]
               if len(f := line.split()) >= 8 and f[6] in inodes and f[5] == "03" and f[7].endswith(".sock"))


def _wait_for_peer_links(g: dict, names: list[str]) -> None:
    """The peers link a moment after they start: wait until every pair is linked (over loopback TCP,
    or the later one's unix socket: under the ACL each dials only the ones after it)."""
    def all_linked() -> bool:
        pids = _pids(g)
        return all(_linked(pids[a], pids[b]) or _unix_accepted(pids[b]) >= i + 1
                   for i, a in enumerate(names) for b in names[i + 1:])
    wait_until(all_linked, 30, f"direct links between {names}")


def _loop_through_a_router_stop(g: dict, peers: list[str] | None = None) -> tuple[int, int]:
    """(commands applied, brake ticks) by the simulator while the router was SIGSTOPped 2 s."""
    if peers:
        _wait_for_peer_links(g, peers)
    with _operator(g) as node:
        wait_until(lambda: _status(node)["commands"] > 2 * RATE_HZ, 60, "commands flowing")
        s0 = _status(node)
        router = _pids(g)["router"]
        os.kill(router, signal.SIGSTOP)
        try:
            time.sleep(2.0)
        finally:
            os.kill(router, signal.SIGCONT)
        s1 = _status(node)
    n = s1["seq"] - s0["seq"]
    assert n >= RATE_HZ, (s0, s1)
    return s1["commands"] - s0["commands"], (s1["stale_ticks"] - s0["stale_ticks"]) + (
        s1["brake_ticks"] - s0["brake_ticks"])


def _listening_ports(pid: int) -> list[int]:
    """TCP ports `pid` listens on."""
    return [lp for lp, _, state in _tcp_sockets(pid) if state == "0A"]


@pytest.mark.slow
def test_the_peer_loop_does_not_cross_the_router_and_admits_no_stranger(tmp_path: Path) -> None:
    with running_graph(tmp_path, *SETS, f"peers={PEERS}", only=LOOP) as g:
        applied, braked = _loop_through_a_router_stop(g, PEERS.split(","))
        # ~100 ticks in 2 s: the peers answered (nearly) all of them with fresh, filtered commands
        assert applied >= 0.8 * 2 * RATE_HZ and braked <= 0.1 * 2 * RATE_HZ, (applied, braked)

        ports = _listening_ports(_pids(g)["safety"])
        assert ports, "the safety peer listens on a loopback port of its own"
        creds = json.loads((g["log_dir"] / "zenoh-auth" / "operator.json").read_text())
        for user in (None, "operator"):  # no credentials; the router's operator identity (not a peer's)
            cfg = zenoh.Config()
            cfg.insert_json5("mode", '"client"')
            cfg.insert_json5("scouting/multicast/enabled", "false")
            cfg.insert_json5("connect/endpoints", json.dumps([f"ws/127.0.0.1:{p}" for p in ports]))  # its ws listener
            cfg.insert_json5("connect/timeout_ms", '{"client": 1500, "peer": 1500, "router": 1500}')
            if user:
                cfg.insert_json5("transport/auth/usrpwd", json.dumps({"user": user,
                                                                      "password": creds["users"][user]}))
            with pytest.raises(zenoh.ZError):
                zenoh.open(cfg).close()


@pytest.mark.slow
def test_the_client_loop_stops_with_the_router(tmp_path: Path) -> None:
    """The contrast that makes the peer test mean something: through the router, a stopped
    router stops the loop and the simulator brakes."""
    with running_graph(tmp_path, *SETS, "peers=", only=LOOP) as g:  # every service a client
        assert not _linked(_pids(g)["simulator"], _pids(g)["controller"])  # clients: only via the router
        applied, braked = _loop_through_a_router_stop(g)
        assert applied <= 0.3 * 2 * RATE_HZ and braked >= 0.5 * 2 * RATE_HZ, (applied, braked)


@pytest.mark.slow
def test_the_fused_loop_reaches_a_goal_behind_a_wall_and_keeps_going_without_the_router(tmp_path: Path) -> None:
    """loop = fused (services.fused: safety and controller in one process, a peer of the
    simulator): the planned goal behind the pocket's wall is reached with no contact (the
    simulator's ground-truth check), filtered commands, terms still on the bus; and with the
    router SIGSTOPped the loop goes on."""
    from tests.graph_helpers import http

    start = "-2.6,0.0,0.6"
    with running_graph(tmp_path, "scene=pocket", f"start={start}", "model=double_integrator", f"rate_hz={RATE_HZ}",
                       "loop=fused", "peers=simulator,fused", only="map_store,fused,simulator,planner,gateway") as g:
        applied, braked = _loop_through_a_router_stop(g, ["simulator", "fused"])
        assert applied >= 0.8 * 2 * RATE_HZ and braked <= 0.1 * 2 * RATE_HZ, (applied, braked)
        code, body = http("POST", f"{g['base']}/goals", {"position": [2.6, 0.0, 0.6], "tolerance": 0.2})
        assert code == 201 and body["status"] == "active", body
        gid = body["id"]
        with _operator(g) as node:
            terms: list[dict] = []
            node.subscribe(node.keys.safety_terms, "safety.terms", terms.append)
            status = wait_until(lambda: (s := http("GET", f"{g['base']}/goals/{gid}")[1])["status"]
                                not in ("active", "planning") and s, 120, "the goal finished")
            assert status["status"] == "reached", status
            assert terms and min(float(t["h"]) for t in terms) >= 0.0
            sim = _status(node)
        assert sim["collisions"] == 0 and not sim["collided"], sim
