"""The fleet bus is authenticated and authorised (deploy.fleet: per-robot identities, the
generated access control, router links with credentials): real Zenoh routers in
subprocesses on 127.0.0.1, linked as in the fleet graph (h1 dials h0). A stranger, a wrong
password and an unauthenticated router are refused; a robot's identity cannot drive another
robot's keys; the site services reach what they serve."""

from __future__ import annotations

import contextlib
import json
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from deploy.fleet import generate
from deploy.fleet_bus import ROUTER_LEASE_MS, fleet_access_control, new_zid, router_config, write_fleet_auth
from shared.osutil import free_port
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode
from tests.helpers_proc import child_env, python_module, start_process, wait_until

PREFIX = "splatpilot"
SITE_MAP = {f"{PREFIX}/site/map/version", f"{PREFIX}/site/map/query", f"{PREFIX}/site/map/update"}


def test_generated_fleet_acl_scopes_each_identity_to_its_robot() -> None:
    g = generate(3, 2, planner=True)
    acl = fleet_access_control(g)
    assert acl["default_permission"] == "deny" and acl["enabled"]
    rules = {r["id"]: r for r in acl["rules"]}
    names = {s["id"] for s in acl["subjects"]}
    assert names == {"site.map_store", "site.fleet_safety", "site.planner", "site.gateway", "h0.monitor", "h1.monitor",
                     "router",
                     "h0.watchdog", "h1.watchdog",
                     *(f"r{i}.{role}" for i in range(3) for role in ("simulator", "controller"))}
    for i in range(3):
        for role in ("simulator", "controller"):
            name = f"r{i}.{role}"
            mine = [r for r in acl["rules"] if r["id"].startswith(name + ".")]
            for r in mine:
                if r["flows"] == ["ingress"]:  # what it may send: only its own robot's keys (a controller: and
                    # the site map's notices and queries, its shield's barrier; services.controller.shielding)
                    reads = role == "controller" and r["id"].endswith((".sub", ".get"))
                    assert all(k.startswith(f"{PREFIX}/r{i}/") or (reads and k in SITE_MAP) for k in r["key_exprs"]), r
    assert set(rules["r1.controller.sub"]["key_exprs"]) & SITE_MAP == {f"{PREFIX}/site/map/version"}
    assert set(rules["r1.controller.get"]["key_exprs"]) & SITE_MAP == {f"{PREFIX}/site/map/query"}
    assert not any("/map/" in k for r in acl["rules"] if r["id"].startswith("r") for k in r["key_exprs"]
                   if not k.startswith(f"{PREFIX}/site/")), "a robot's own map/* keys: nobody serves them in a fleet"
    assert rules["r1.controller.pub"]["key_exprs"] == sorted(
        f"{PREFIX}/r1/{k}" for k in ("ctrl/cmd", "ctrl/goal_status", "ctrl/telemetry", "ctrl/telemetry_slow"))
    assert rules["site.fleet_safety.pub"]["key_exprs"] == [f"{PREFIX}/r{i}/safety/terms" for i in range(3)]
    assert f"{PREFIX}/r2/ctrl/goal" in rules["site.gateway.get"]["key_exprs"]
    # the site planner answers every robot's plan requests and publishes their routes, nothing else of theirs
    assert rules["site.planner.pub"]["key_exprs"] == [f"{PREFIX}/r{i}/plan/path" for i in range(3)]
    assert set(rules["site.planner.queryable"]["key_exprs"]) >= {f"{PREFIX}/r{i}/plan/request" for i in range(3)}
    assert f"{PREFIX}/r1/plan/request" in rules["r1.controller.get"]["key_exprs"]
    assert "site.gateway.pub" in rules and all(k.startswith(f"{PREFIX}/site/")
                                               for k in rules["site.gateway.pub"]["key_exprs"])
    assert "h0.monitor.pub" not in rules and "h0.monitor.queryable" not in rules  # monitors only watch
    # every robot-keyed publication has exactly one owner among the identities
    owners: dict[str, list[str]] = {}
    for r in acl["rules"]:
        if r["id"].endswith(".pub"):
            for k in r["key_exprs"]:
                owners.setdefault(k, []).append(r["id"])
    assert all(len(v) == 1 for v in owners.values()), {k: v for k, v in owners.items() if len(v) > 1}


@contextlib.contextmanager
def fleet_routers(tmp: Path, rogue: bool = False) -> Iterator[tuple[dict[str, str], dict[str, str]]]:
    """h0 and h1 routers as the supervisor starts them for a fleet graph (one auth dir, h1 dialling h0
    as "router"); with `rogue`, a third router without credentials dialling h0. Yields (endpoints, users)."""
    g = generate(2, 2)
    zids = {h: new_zid() for h in ("h0", "h1", "rogue")}
    users = write_fleet_auth(g, tmp / "zenoh-auth", {"h0": zids["h0"], "h1": zids["h1"]})
    eps = {h: f"tcp/127.0.0.1:{free_port()}" for h in ("h0", "h1", "rogue")}
    with contextlib.ExitStack() as stack:
        for h in ("h0", "h1", "rogue") if rogue else ("h0", "h1"):
            cfg = tmp / f"zenoh-router.{h}.json5"
            cfg.write_text(router_config(ROUTER_LEASE_MS, zids[h]))
            args = ["--listen", eps[h], "--robot", h, "--zenoh-config", str(cfg)]
            if h != "rogue":
                args += ["--auth-dir", str(tmp / "zenoh-auth")]
            env = child_env(**({"SPLATPILOT_ZENOH_CONNECT": eps["h0"]} if h != "h0" else {}))
            p = stack.enter_context(start_process(python_module("services.router", *args), tmp / f"{h}.log", env))
            p.wait_for_log("router: listening")
        yield eps, users


def node(name: str, robot: str, username: str, password: str | None, endpoint: str) -> ServiceNode:
    cfg = zenoh_config(connect=[endpoint], connect_timeout_ms=3000)
    if password is not None:
        cfg.insert_json5("transport/auth/usrpwd", json.dumps({"user": username, "password": password}))
    return ServiceNode(name, Keys(robot, PREFIX), cfg).open()


@pytest.mark.slow
def test_fleet_bus_refuses_strangers_and_cross_robot_commands(tmp_path: Path, monkeypatch: pytest.MonkeyPatch
                                                             ) -> None:
    for var in ("SPLATPILOT_ZENOH_CREDENTIALS", "SPLATPILOT_ZENOH_USER", "SPLATPILOT_ZENOH_PASSWORD"):
        monkeypatch.delenv(var, raising=False)
    r0, r1 = Keys("r0", PREFIX), Keys("r1", PREFIX)
    with fleet_routers(tmp_path, rogue=True) as (eps, users):
        # strangers: no credentials, a wrong password, a known user with another's password
        for user, pw, ep in ((None, None, eps["h0"]), (None, None, eps["h1"]), ("r0.controller", "wrong", eps["h1"]),
                             ("nobody", users["r0.controller"], eps["h0"])):
            cfg = zenoh_config(connect=[ep], connect_timeout_ms=1500)
            if user is not None:
                cfg.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": pw}))
            with pytest.raises(zenoh.ZError):
                zenoh.open(cfg).close()
        # the robot's simulator on h1, its controller and the site services on h0 (across the link)
        sim0 = node("simulator", "r0", "r0.simulator", users["r0.simulator"], eps["h1"])
        ctrl0 = node("controller", "r0", "r0.controller", users["r0.controller"], eps["h0"])
        ctrl1_h0 = node("controller", "r1", "r1.controller", users["r1.controller"], eps["h0"])
        ctrl1_h1 = node("controller", "r1", "r1.controller", users["r1.controller"], eps["h1"])
        sim1 = node("simulator", "r1", "r1.simulator", users["r1.simulator"], eps["h1"])
        gw = node("gateway", "site", "site.gateway", users["site.gateway"], eps["h0"])
        rogue_client = node("controller", "r0", "r0.controller", None, eps["rogue"])  # the rogue router is open
        nodes = (sim0, ctrl0, ctrl1_h0, ctrl1_h1, sim1, gw, rogue_client)
        try:
            cmds: list[dict] = []
            lock = threading.Lock()

            def on_cmd(b: dict) -> None:
                with lock:
                    cmds.append(b)

            sim0.subscribe(r0.ctrl_cmd, "ctrl.cmd", on_cmd)

            def own_command_arrives() -> bool:  # through both routers: the link authenticated
                ctrl0.publish(r0.ctrl_cmd, "ctrl.cmd", {"stamp": 0, "u": [0.0], "who": "r0.controller"})
                time.sleep(0.05)
                with lock:
                    return bool(cmds)
            wait_until(own_command_arrives, 15, "r0's controller's command at r0's simulator (h0 -> h1)")
            # forgeries with valid credentials of another robot (on either router), a simulator
            # publishing its own subscription, and a client of the rogue (unauthenticated) router
            for forger in (ctrl1_h0, ctrl1_h1, sim1, gw, sim0, rogue_client):
                for _ in range(5):
                    forger.publish(r0.ctrl_cmd, "ctrl.cmd", {"stamp": 1, "u": [-50.0], "who": forger.name + "@"
                                                             + str(id(forger))})
            time.sleep(0.7)
            ctrl0.publish(r0.ctrl_cmd, "ctrl.cmd", {"stamp": 2, "u": [0.0], "who": "r0.controller"})
            wait_until(lambda: any(c["stamp"] == 2 for c in cmds), 5, "r0's controller's later command")
            with lock:
                forged = [c for c in cmds if c["stamp"] == 1 and c["who"] != f"simulator@{id(sim0)}"]
            assert not forged, forged  # (the simulator's own put is delivered in its own session only)
            # queries: the gateway reaches r0's goal queryable; r1's controller does not
            calls: list[str] = []
            ctrl0.queryable(r0.ctrl_goal, lambda b: (calls.append(str(b.get("who"))), {"ok": True})[1],
                            kind="ctrl.goal")
            query = {"op": "cancel", "id": "g1"}
            wait_until(lambda: gw.get(r0.ctrl_goal, "ctrl.goal", {**query, "who": "gw"}, timeout=1.0), 10,
                       "the gateway's goal query answered")
            for forger in (ctrl1_h0, ctrl1_h1, rogue_client):
                assert not forger.get(r0.ctrl_goal, "ctrl.goal", {**query, "who": forger.name}, timeout=0.7)
            assert set(calls) == {"gw"}, calls
            # r1's own keys still work for r1 (it is refused r0's, not the bus)
            got: list[dict] = []
            sim1.subscribe(r1.ctrl_cmd, "ctrl.cmd", got.append)

            def r1_command_arrives() -> bool:
                ctrl1_h0.publish(r1.ctrl_cmd, "ctrl.cmd", {"stamp": 3, "u": [0.0], "who": "r1.controller"})
                time.sleep(0.05)
                return bool(got)
            wait_until(r1_command_arrives, 10, "r1's controller's command at r1's simulator")
        finally:
            for n in nodes:
                n.close()
        assert "usrpwd authentication, access control" in (tmp_path / "h0.log").read_text()
