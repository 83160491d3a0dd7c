"""shared/wire/stall.py's StallWatch and deploy/watchdog.py's fleet rules on synthetic heartbeats (no
Zenoh): a silent process is a stall within after_s + one heartbeat while the others' arrive; no
verdict while the bus is down; keys are per robot in a fleet (a stopped simulator does not make
its idle controller, or another robot's, look stalled); a partition (a robot's heartbeats gone)
is not a stall of the site's safety service, a safety service that stops answering is; a
verdict is given once per process and never for one that exited; a bad rules file is refused."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from deploy.fleet import STALL_RULES, generate
from deploy.fleet_bus import watchdog_roots
from deploy.watchdog import RulesError, Watchdog, fleet_name, qualify, resolve_rule
from shared.wire.stall import StallRule, StallWatch

PREFIX, SITE = "splatpilot", "site"


def test_silence_is_a_stall_only_while_the_others_are_heard() -> None:
    w = StallWatch()
    rule = StallRule(after_s=0.8, output="sim/state")
    t, n = 0.0, 0
    while t < 6.0:  # past the warm-up (warmup_s 5 s after alive)
        n += 5
        w.heartbeat(t, {"service": "sim", "pid": 1, "sent": {"sim/state": n}}, 1, "sim/state")
        w.heartbeat(t, {"service": "other", "pid": 2, "sent": {}}, 2)
        assert w.verdict("sim", 1, rule, 0.0, t + 0.01) is None
        t += 0.1
    t_stop = t
    found = None
    while t < t_stop + 3.0:  # SIGSTOP: only the other one's heartbeat arrives
        w.heartbeat(t, {"service": "other", "pid": 2, "sent": {}}, 2)
        found = w.verdict("sim", 1, rule, 0.0, t + 0.01)
        if found:
            break
        t += 0.1
    assert found is not None and found.startswith("no heartbeat for"), found
    assert t + 0.01 - t_stop <= 1.0
    # the same silence while nobody is heard (the router down): no verdict
    assert w.verdict("sim", 1, rule, 0.0, t + 2.0) is None
    # another process under the same name (a new incarnation) starts with an empty track
    assert w.track("sim", 99).hb_at is None


def beat(dog: Watchdog, at: float, root: str, service: str, pid: int, sent: dict[str, int]) -> None:
    dog.heartbeat(at, root, {"service": service, "pid": pid, "seq": 0, "sent": sent, "received": {}})


def rules_for(host: str, graph: dict) -> Watchdog:
    rules = {s["name"]: resolve_rule(s["robot"], s["stall"], PREFIX, SITE, s["name"])
             for s in graph["service"] if s["host"] == host}
    return Watchdog(PREFIX, SITE, rules)


def test_fleet_keys_are_per_robot_and_a_stopped_simulator_idles_its_controller() -> None:
    g = generate(2, 2)  # both robots on h1
    dog = rules_for("h1", g)
    assert set(dog.rules) == {"r0.simulator", "r0.controller", "r1.simulator", "r1.controller"}
    assert dog.rules["r0.controller"].input == "splatpilot/r0/sim/state"
    me = os.getpid()  # a live process for every service (pid_running)
    n = {"r0": 0, "r1": 0}
    t = 0.0

    def robot(root: str, states: bool, answers: bool) -> None:
        if states:
            n[root] += 5
            beat(dog, t, root, "simulator", me, {"sim/state": n[root]})
        beat(dog, t, root, "controller", me, {"ctrl/cmd": n[root] if answers else 0})

    while t < 6.0:
        robot("r0", True, True)
        robot("r1", True, True)
        assert dog.verdicts(t + 0.01) == []
        t += 0.1
    t_stop = t  # r0's simulator stopped: r0's controller hears no state and sends nothing (idle)
    verdicts = []
    while t < t_stop + 3.0:
        robot("r0", False, True)
        robot("r1", True, True)
        verdicts += dog.verdicts(t + 0.01)
        t += 0.1
    assert [(name, reason.split(" for")[0]) for name, _, reason in verdicts] == [("r0.simulator", "no heartbeat")]
    assert verdicts[0][1] == me


def test_a_partition_is_not_a_stall_of_the_site_but_a_silent_safety_service_is() -> None:
    g = generate(2, 3)  # r0 on h1, r1 on h2, the site on h0
    assert watchdog_roots(g, "h0") == ["r0", "r1", "site"] and watchdog_roots(g, "h1") == ["r0"]
    dog = rules_for("h0", g)
    assert dog.rules["fleet_safety"].input == "splatpilot/*/sim/state"
    me = os.getpid()
    n = {"r0": 0, "r1": 0}
    terms = {"r0": 0, "r1": 0}
    t = 0.0

    def tick(heard: tuple[str, ...], answered: tuple[str, ...]) -> None:
        for r in heard:
            n[r] += 5
            beat(dog, t, r, "simulator", me, {"sim/state": n[r]})
        for r in answered:
            terms[r] += 5
        beat(dog, t, SITE, "fleet_safety", me, {f"{PREFIX}/{r}/safety/terms": k for r, k in terms.items()})
        beat(dog, t, SITE, "gateway", me, {"params": 1})
        beat(dog, t, SITE, "map_store", me, {"map/version": 1})

    while t < 6.0:
        tick(("r0", "r1"), ("r0", "r1"))
        assert dog.verdicts(t + 0.01) == []
        t += 0.1
    while t < 9.0:  # h1 cut: r0 unheard, unanswered; r1 answered
        tick(("r1",), ("r1",))
        assert dog.verdicts(t + 0.01) == []
        t += 0.1
    while t < 12.0:  # every robot host cut: no input, no output: idle
        tick((), ())
        assert dog.verdicts(t + 0.01) == []
        t += 0.1
    while t < 13.0:  # back
        tick(("r0", "r1"), ("r0", "r1"))
        assert dog.verdicts(t + 0.01) == []
        t += 0.1
    t_last = t - 0.1
    verdicts = []
    while t < t_last + 3.0:  # a stuck handler: states keep arriving, no terms
        tick(("r0", "r1"), ())
        verdicts += dog.verdicts(t + 0.01)
        t += 0.1
    assert len(verdicts) == 1, verdicts  # once per process
    name, _, reason = verdicts[0]
    assert name == "fleet_safety" and "sim/state arriving but no splatpilot/*/safety/terms" in reason, reason


def test_no_verdict_for_a_process_that_exited() -> None:
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    for pid, expected in ((os.getpid(), 1), (gone.pid, 0)):  # the same silence, a live and an exited process
        dog = Watchdog(PREFIX, SITE, {"r0.controller": StallRule(after_s=0.8)})
        for k in range(80):
            t = k * 0.1
            if t < 6.0:
                beat(dog, t, "r0", "controller", pid, {})
            beat(dog, t, "r0", "simulator", os.getpid(), {})
        assert len(dog.verdicts(8.0)) == expected, pid


def test_names_keys_and_bad_rules(tmp_path: Path) -> None:
    assert fleet_name("r3", "controller", SITE) == "r3.controller" and fleet_name(SITE, "gateway", SITE) == "gateway"
    q = qualify({"service": "fleet_safety", "pid": 1, "sent": {"splatpilot/r0/safety/terms": 2,
                                                               "splatpilot/r1/safety/terms": 3, "map/version": 1}},
                SITE, PREFIX, SITE)
    assert q["sent"]["splatpilot/*/safety/terms"] == 5 and q["sent"]["splatpilot/site/map/version"] == 1
    assert set(STALL_RULES) == {s["role"] for s in generate(2, 2, planner=True)["service"]}
    for bad in ({"after_s": 0}, {"after_s": "soon"}, {"input": "sim/state"}, {"after_s": 1, "what": 2}):
        with pytest.raises(RulesError):
            resolve_rule("r0", bad, PREFIX, SITE, "r0.controller")
    path = tmp_path / "rules.json"
    path.write_text(json.dumps({"prefix": PREFIX, "site": SITE, "roots": ["r0"],
                                "services": {"r0.controller": {"robot": "r0", "stall": {"after_s": -1}}}}))
    with pytest.raises(RulesError, match="after_s"):
        Watchdog.from_file(path)
    path.write_text("{not json")
    with pytest.raises(RulesError):
        Watchdog.from_file(path)
