"""The supervisor's stall rule on synthetic heartbeats (no processes): an input that resumes
after a pause (a SIGSTOPped simulator continued) is not a stall of the services that answer it,
although the sender's heartbeat arrives before the one that shows the answer; a service that
stops answering while its input keeps arriving is a stall within after_s + one heartbeat."""

from __future__ import annotations

from pathlib import Path

from deploy.graph import load_graph
from deploy.supervisor import Supervisor
from tests.helpers_proc import ROOT


class FakePopen:
    def __init__(self, pid: int) -> None:
        self.pid = pid
        self.killed = False

    def poll(self) -> int | None:
        return -9 if self.killed else None

    def kill(self) -> None:
        self.killed = True


def test_resumed_input_is_not_a_stall_but_a_silent_answerer_is(tmp_path: Path) -> None:
    sup = Supervisor(load_graph(ROOT / "deploy" / "graph.toml", tmp_path), tmp_path)
    pids = {"simulator": 200, "safety": 100, "gateway": 300}
    for name, pid in pids.items():
        c = sup.children[name]
        c.popen, c.state, c.alive_since = FakePopen(pid), "alive", 0.0  # type: ignore[assignment]
    count = {"sim": 0, "terms": 0}

    def beat(at: float, name: str) -> None:
        sent = {"simulator": {"sim/state": count["sim"]}, "safety": {"safety/terms": count["terms"]},
                "gateway": {"params": 1}}[name]
        sup.health.put((at, {"service": name, "pid": pids[name], "sent": sent}))

    def check(now: float) -> bool:
        sup._handle_health()
        sup._check_stall(sup.children["safety"], now)
        return sup.children["safety"].kill_reason is not None

    t = 10.0  # past the warm-up
    while t < 12.0:  # both running: every state answered
        count["sim"] += 5
        count["terms"] += 5
        for n in pids:
            beat(t, n)
        assert not check(t + 0.01)
        t += 0.1
    # the simulator stopped for 3 s (no heartbeats from it); safety idles, its heartbeat goes on
    while t < 15.0:
        beat(t, "safety")
        beat(t, "gateway")
        assert not check(t + 0.01)
        t += 0.1
    # it resumes: its heartbeat (sim/state grew) comes 0.05 s before safety's (terms grew)
    count["sim"] += 5
    beat(t, "simulator")
    beat(t, "gateway")
    assert not check(t + 0.01), sup.children["safety"].kill_reason
    count["terms"] += 5
    beat(t + 0.05, "safety")
    assert not check(t + 0.06)
    t += 0.1
    # safety stops answering, the states keep coming: a stall within after_s (0.8 s) + a heartbeat
    t_last = t - 0.05
    found = None
    while t < t_last + 2.0:
        count["sim"] += 5
        for n in pids:
            beat(t, n)
        if check(t + 0.01):
            found = t + 0.01
            break
        t += 0.1
    assert found is not None and found - t_last <= 1.0, (found, t_last)
    assert "arriving but no safety/terms" in (sup.children["safety"].kill_reason or "")


def test_a_router_restart_is_not_a_stall(tmp_path: Path) -> None:
    """After a router restart the services reconnect one by one: the first heartbeats back do not
    make the ones still reconnecting look stalled (BUS_RETURN_GRACE_S); a SIGSTOP is still found."""
    from shared.wire.stall import BUS_RETURN_GRACE_S

    sup = Supervisor(load_graph(ROOT / "deploy" / "graph.toml", tmp_path), tmp_path)
    pids = {"simulator": 200, "safety": 100, "gateway": 300}
    for name, pid in pids.items():
        c = sup.children[name]
        c.popen, c.state, c.alive_since = FakePopen(pid), "alive", 0.0  # type: ignore[assignment]
    n = [0]

    def beat(at: float, names: tuple[str, ...]) -> None:
        n[0] += 5
        for name in names:
            sent = {"simulator": {"sim/state": n[0]}, "safety": {"safety/terms": n[0]}, "gateway": {"params": n[0]}}
            sup.health.put((at, {"service": name, "pid": pids[name], "sent": sent[name]}))

    def stalled(now: float) -> bool:
        sup._handle_health()
        sup._check_stall(sup.children["safety"], now)
        return sup.children["safety"].kill_reason is not None

    t = 10.0
    while t < 12.0:
        beat(t, tuple(pids))
        assert not stalled(t + 0.01)
        t += 0.1
    t += 2.0  # the router is down for 2 s: no heartbeats at all
    t_back = t
    while t < t_back + 2.0:  # the gateway and the simulator are back; safety reconnects 2 s later
        beat(t, ("gateway", "simulator"))
        assert not stalled(t + 0.01), sup.children["safety"].kill_reason
        t += 0.1
    while t < t_back + BUS_RETURN_GRACE_S + 1.0:
        beat(t, tuple(pids))
        assert not stalled(t + 0.01), sup.children["safety"].kill_reason
        t += 0.1
    t_stop = t  # now a SIGSTOP of safety: found within after_s + a heartbeat
    while t < t_stop + 2.0:
        beat(t, ("gateway", "simulator"))
        if stalled(t + 0.01):
            break
        t += 0.1
    assert sup.children["safety"].kill_reason is not None and t - t_stop <= 1.0


def test_its_own_heartbeat_does_not_make_the_bus_look_up(tmp_path: Path) -> None:
    """The supervisor hears its own heartbeat through its own session while the router is stopped:
    that is not "the others' heartbeats arrive", so the loop services are not killed as stalled."""
    import os

    sup = Supervisor(load_graph(ROOT / "deploy" / "graph.toml", tmp_path), tmp_path)
    c = sup.children["safety"]
    c.popen, c.state, c.alive_since = FakePopen(100), "alive", 0.0  # type: ignore[assignment]
    t = 10.0
    while t < 11.0:
        sup.health.put((t, {"service": "safety", "pid": 100, "sent": {"safety/terms": int(t * 50)}}))
        sup.health.put((t, {"service": "gateway", "pid": 300, "sent": {"params": 1}}))
        t += 0.1
    while t < 14.0:  # the router stopped: only the supervisor's own heartbeat comes back
        sup.health.put((t, {"service": "supervisor", "pid": os.getpid(), "sent": {}}))
        sup._handle_health()
        sup._check_stall(c, t + 0.01)
        assert c.kill_reason is None, c.kill_reason
        t += 0.1


def test_no_output_verdict_while_the_bus_is_down(tmp_path: Path) -> None:
    """While no heartbeat arrives from anyone (a stopped router), the simulator's "no sim/state"
    rule gives no verdict: its output cannot be seen, not known to be missing."""
    sup = Supervisor(load_graph(ROOT / "deploy" / "graph.toml", tmp_path), tmp_path)
    c = sup.children["simulator"]
    c.popen, c.state, c.alive_since = FakePopen(200), "alive", 0.0  # type: ignore[assignment]
    t = 10.0
    while t < 11.0:
        sup.health.put((t, {"service": "simulator", "pid": 200, "sent": {"sim/state": int(t * 50)}}))
        sup.health.put((t, {"service": "gateway", "pid": 300, "sent": {"params": 1}}))
        t += 0.1
    sup._handle_health()
    for dt in (0.5, 1.0, 2.0, 4.0):  # the router stopped: nothing arrives
        sup._check_stall(c, t + dt)
        assert c.kill_reason is None, c.kill_reason
