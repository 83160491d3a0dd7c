"""The authenticated, authorised bus (issue 13): the key table of shared.wire.acl, the router's
generated access control, and a real router subprocess that refuses sessions without
credentials and drops puts/queries that the table does not allow."""

from __future__ import annotations

import json
import os
import stat
import threading
import time
from pathlib import Path

import pytest
import zenoh

from shared.wire.acl import REPLACES, TABLE, access_control, check_table, owners, write_auth_dir
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode
from tests.helpers_proc import ROOT, router, wait_until

KEYS = Keys("r0")


def test_table_is_valid_and_each_key_has_one_owner() -> None:
    check_table(TABLE)
    assert owners("pub", "sim/state") == ["simulator", "ros_robot"]  # ros_robot: in the simulator's place
    assert owners("pub", "ctrl/cmd") == ["controller", "fused"]
    assert owners("pub", "params") == ["gateway"]
    assert owners("pub", "safety/terms") == ["safety", "fused"]
    assert owners("queryable", "sim/control") == ["simulator"]
    assert owners("queryable", "map/update") == ["map_store"]
    assert owners("pub", "plan/path") == ["planner"] and owners("queryable", "plan/request") == ["planner"]
    assert owners("queryable", "eig/predict") == ["eig"] and "eig/predict" in TABLE["planner"]["get"]
    # one owner per key among the services of a run: the default graph, and each variant in
    # which an identity replaces others (REPLACES: fused = safety + controller in one process)
    runs = [{n: e for n, e in TABLE.items() if n not in REPLACES}]
    for alt, replaced in REPLACES.items():
        runs.append({n: e for n, e in TABLE.items() if n not in replaced and (n == alt or n not in REPLACES)})
        for role in ("pub", "queryable", "get"):  # it may do what those did, and no more
            assert set(TABLE[alt].get(role, [])) <= {k for r in replaced for k in TABLE[r].get(role, [])}, (alt, role)
    for run in runs:
        for role in ("pub", "queryable"):
            for rel in {k for e in run.values() for k in e.get(role, [])}:
                assert len(owners(role, rel, run)) == 1, (role, rel, sorted(run))
    assert not TABLE["operator"].get("pub") and not TABLE["operator"].get("queryable")
    with pytest.raises(ValueError, match="not a key"):
        check_table({"x": {"pub": ["sim/nothing"]}})
    with pytest.raises(ValueError, match="unknown role"):
        check_table({"x": {"publish": ["sim/state"]}})


def test_graph_keys_agree_with_the_table(tmp_path: Path) -> None:
    """deploy/graph.toml's pubs/subs/queryables/gets (documentation) never grant more than the table."""
    from deploy.graph import load_graph

    graph = load_graph(ROOT / "deploy" / "graph.toml", tmp_path)
    role_of = {"pubs": "pub", "subs": "sub", "queryables": "queryable", "gets": "get"}
    for s in graph.services:
        keys = getattr(s, "keys", None)
        if not isinstance(keys, dict) or s.name not in TABLE:
            continue
        for role, rels in keys.items():
            for rel in rels:
                if rel.startswith(("alive/", "health/")):  # watching tokens and heartbeats: `watch`
                    assert TABLE[s.name].get("watch"), (s.name, rel)
                    continue
                assert rel in TABLE[s.name].get(role_of[role], []), f"{s.name} {role} {rel}: not in shared.wire.acl"


def test_generated_access_control_is_default_deny() -> None:
    ac = access_control(KEYS)
    assert ac["enabled"] is True and ac["default_permission"] == "deny"
    rules = {r["id"]: r for r in ac["rules"]}
    assert rules["simulator.pub"]["key_exprs"] == sorted(
        f"{KEYS.root}/{k}" for k in ("sim/state", "sim/state_slow", "sim/collision", "sim/observation"))
    assert rules["simulator.pub"]["flows"] == ["ingress"]
    assert {s["id"] for s in ac["subjects"]} == set(TABLE)
    assert all(r["permission"] == "allow" for r in ac["rules"])


def test_auth_dir_is_private(tmp_path: Path) -> None:
    users = write_auth_dir(tmp_path / "auth", ["simulator", "controller"])
    d = tmp_path / "auth"
    assert stat.S_IMODE(os.stat(d).st_mode) == 0o700
    for name in ("users.txt", "credentials.json", "acl.json"):
        assert stat.S_IMODE(os.stat(d / name).st_mode) == 0o600, name
    assert set(users) == {"router", "simulator", "controller"}
    assert len(set(users.values())) == 3 and all(len(p) >= 24 for p in users.values())
    lines = (d / "users.txt").read_text().splitlines()
    assert sorted(lines) == sorted(f"{u}:{p}" for u, p in users.items())
    assert json.loads((d / "credentials.json").read_text())["users"] == users


def _client(endpoint: str, user: str | None, password: str | None, timeout_ms: int = 1500) -> zenoh.Session:
    cfg = zenoh_config(connect=[endpoint], connect_timeout_ms=timeout_ms)
    if user is not None:
        cfg.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password}))
    return zenoh.open(cfg)


def _creds(log_dir: Path) -> dict[str, str]:
    return json.loads((log_dir / "zenoh-auth" / "credentials.json").read_text())["users"]


def test_router_refuses_sessions_without_credentials(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    with router(tmp_path) as endpoint:
        monkeypatch.delenv("SPLATPILOT_ZENOH_CREDENTIALS")  # this test picks its credentials itself
        creds = _creds(tmp_path)
        for user, password in ((None, None), ("simulator", "wrong-password"), ("nobody", creds["simulator"])):
            t0 = time.monotonic()
            with pytest.raises(zenoh.ZError):
                _client(endpoint, user, password).close()
            assert time.monotonic() - t0 < 10
        ok = _client(endpoint, "simulator", creds["simulator"])
        try:
            assert ok.info.routers_zid()
        finally:
            ok.close()


def _node(name: str, endpoint: str, creds: dict[str, str]) -> ServiceNode:
    cfg = zenoh_config(connect=[endpoint])
    cfg.insert_json5("transport/auth/usrpwd", json.dumps({"user": name, "password": creds[name]}))
    return ServiceNode(name, KEYS, cfg)


def test_a_service_cannot_put_or_answer_another_services_keys(tmp_path: Path) -> None:
    with router(tmp_path, acl=True) as endpoint:
        creds = _creds(tmp_path)
        sim, ctrl, gw, intruder, safety = (_node(n, endpoint, creds).open()
                                           for n in ("simulator", "controller", "gateway", "intruder", "safety"))
        try:
            states: list[dict] = []
            cmds: list[dict] = []
            lock = threading.Lock()
            ctrl.subscribe(KEYS.sim_state, "sim.state", lambda b: (lock.acquire(), states.append(b), lock.release()))
            sim.subscribe(KEYS.ctrl_cmd, "ctrl.cmd", lambda b: (lock.acquire(), cmds.append(b), lock.release()))
            # the simulator's sim/state arrives (routes take a moment to settle)
            def state_arrives() -> bool:
                sim.publish(KEYS.sim_state, "sim.state", {"stamp": 0, "seq": 0, "x": [0.0], "who": "simulator"})
                time.sleep(0.05)
                return bool(states)
            wait_until(state_arrives, 10, "the simulator's state at the controller")
            ctrl.publish(KEYS.ctrl_cmd, "ctrl.cmd", {"stamp": 0, "u": [0.0], "who": "controller"})
            wait_until(lambda: cmds, 5, "the controller's command at the simulator")
            # forgeries, from sessions with valid credentials
            for forger in (gw, intruder, safety):
                forger.publish(KEYS.sim_state, "sim.state", {"stamp": 1, "seq": 1, "x": [9.0], "who": forger.name})
                forger.publish(KEYS.ctrl_cmd, "ctrl.cmd", {"stamp": 1, "u": [-50.0], "who": forger.name})
            sim.publish(KEYS.ctrl_cmd, "ctrl.cmd", {"stamp": 1, "u": [-50.0], "who": "simulator"})  # sub, not pub
            time.sleep(0.5)
            sim.publish(KEYS.sim_state, "sim.state", {"stamp": 2, "seq": 2, "x": [0.0], "who": "simulator"})
            wait_until(lambda: any(s["stamp"] == 2 for s in states), 5, "the simulator's later state")
            with lock:
                assert {s["who"] for s in states} == {"simulator"}, states
                assert {c["who"] for c in cmds} <= {"controller", "simulator"}  # its own put, delivered locally
                assert not any(c["who"] in ("gateway", "intruder", "safety") for c in cmds)

            # queries: only an allowed getter reaches the queryable; a spoofed queryable gets nothing
            calls: list[str] = []
            sim.queryable(KEYS.sim_control, lambda b: (calls.append(b.get("who", "?")), {"seq": 1})[1],
                          kind="sim.control")
            ctrl.queryable(KEYS.sim_control, lambda b: {"spoofed": True}, kind="sim.control")
            replies = wait_until(lambda: gw.get(KEYS.sim_control, "sim.control", {"op": "status", "who": "gw"}), 10,
                                 "a reply to the gateway's sim/control")
            assert all(not r.get("spoofed") for r in replies), replies
            for forger in (intruder, safety, ctrl):  # (ctrl's own local queryable answers it: that is all)
                got = forger.get(KEYS.sim_control, "sim.control", {"op": "pause", "who": forger.name}, timeout=0.5)
                assert all(r.get("spoofed") for r in got), (forger.name, got)
            assert set(calls) == {"gw"}, calls
        finally:
            for n in (sim, ctrl, gw, intruder, safety):
                n.close()
