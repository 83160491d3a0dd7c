"""The gateway's goal table survives a restart (issue 14 item 2): with --goals-file it is saved
atomically on every change; a gateway killed with SIGKILL and started again knows every goal,
finished ones included, with its position and tolerance (GET /goals/{id} is not 404). A file
that does not parse is moved aside and the gateway starts with an empty table.
Also: the gateway's stall rules (the health panel's flag) are the graph's."""

from __future__ import annotations

import json
import signal
from pathlib import Path

import pytest

from deploy.graph import load_graph
from services.gateway.state import STALL_RULES
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode
from tests.gateway_helpers import start_gateway
from tests.helpers_proc import ROOT, router, wait_until

KEYS = Keys("r0")


def test_stall_rules_match_the_graph(tmp_path: Path) -> None:
    graph = load_graph(ROOT / "deploy" / "graph.toml", tmp_path)
    rules = {s.name: s.stall for s in graph.services if s.stall}
    assert rules == STALL_RULES  # StallRule values: input, output, after_s, startup_s, warmup_s


def test_goals_survive_a_gateway_kill(tmp_path: Path) -> None:
    goals_file = tmp_path / "gateway.goals.json"
    with router(tmp_path) as endpoint:
        gw = start_gateway(tmp_path, endpoint, "--goals-file", str(goals_file))
        try:
            with ServiceNode("controller", KEYS, zenoh_config(connect=[endpoint])) as ctrl:
                def status(gid: str, st: str, pos: list[float]) -> None:
                    ctrl.publish(KEYS.ctrl_goal_status, "ctrl.goal_status",
                                 {"id": gid, "status": st, "reason": "", "position": pos, "tolerance": 0.25})

                def known(gid: str, st: str) -> bool:
                    r = gw.http.get(f"/goals/{gid}")
                    return r.status_code == 200 and r.json()["status"] == st

                status("done-1", "active", [1.0, 2.0, 0.6])
                status("done-1", "reached", [1.0, 2.0, 0.6])
                status("live-2", "active", [-1.0, 0.5, 0.6])
                wait_until(lambda: known("done-1", "reached") and known("live-2", "active"), 10, "both goals")
                wait_until(lambda: goals_file.exists() and len(json.loads(goals_file.read_text())["goals"]) == 2, 5,
                           "the table saved")
                gw.proc.stop(signal.SIGKILL, grace=5)
                gw.http.close()
                gw = start_gateway(tmp_path, endpoint, "--goals-file", str(goals_file), name="gateway2")
                done = gw.http.get("/goals/done-1")
                assert done.status_code == 200, done.text
                d = done.json()
                assert d["status"] == "reached" and d["position"] == pytest.approx([1.0, 2.0, 0.6])
                assert d["tolerance"] == pytest.approx(0.25)
                live = gw.http.get("/goals/live-2").json()
                assert live["position"] == pytest.approx([-1.0, 0.5, 0.6]) and live["tolerance"] == pytest.approx(0.25)
                assert [g["id"] for g in gw.http.get("/goals").json()] == ["done-1", "live-2"]
                status("live-2", "reached", [-1.0, 0.5, 0.6])  # the controller finishes it
                wait_until(lambda: known("live-2", "reached"), 10, "live-2 reached after the restart")
        finally:
            gw.http.close()
            assert gw.proc.stop() == 0, gw.proc.log()

        # a damaged file: moved aside, an empty table
        goals_file.write_text('{"goals": [{"id": ')
        gw = start_gateway(tmp_path, endpoint, "--goals-file", str(goals_file), name="gateway3")
        try:
            assert gw.http.get("/goals").json() == []
            assert (tmp_path / "gateway.goals.json.bad").exists()
        finally:
            gw.http.close()
            assert gw.proc.stop() == 0, gw.proc.log()
