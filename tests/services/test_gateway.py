"""The gateway as a real process: uvicorn in a subprocess, a real Zenoh router, and this
test process as the other services (fake controller, simulator, map store) on Zenoh."""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from shared.params import PARAM_SPECS, Params
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode
from tests.gateway_helpers import AUTH, TOKEN, Gw, start_gateway
from tests.helpers_proc import router, wait_until, ws_records

KEYS = Keys("r0")


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Gw, ServiceNode]]:
    log_dir = tmp_path_factory.mktemp("gateway")
    with router(log_dir) as endpoint:
        gw = start_gateway(log_dir, endpoint)
        try:
            with ServiceNode("tester", KEYS, zenoh_config(connect=[endpoint]), announce=True) as node:
                yield gw, node
        finally:
            gw.http.close()
            rc = gw.proc.stop()
            assert rc == 0, gw.proc.log()  # SIGINT: a clean uvicorn shutdown


def params_now(gw: Gw) -> dict:
    r = gw.http.get("/params")
    assert r.status_code == 200
    return r.json()


# ----------------------------------------------------------------------------- auth


@pytest.mark.parametrize("headers", [{}, {"Authorization": "Bearer wrong"}, {"Authorization": f"Basic {TOKEN}"}],
                         ids=["missing", "wrong", "not-bearer"])
@pytest.mark.parametrize("method,path,body", [
    ("POST", "/goals", {"position": [1.0, 2.0, 0.0]}),
    ("DELETE", "/goals/abc", None),
    ("PATCH", "/params", {"eps": 0.8}),
    ("PATCH", "/params", {"eps": float("nan")}),  # auth comes before validation
    ("POST", "/sim/reset", None),
])
def test_mutating_endpoints_need_the_token(stack: Any, headers: dict, method: str, path: str, body: Any) -> None:
    gw, _ = stack
    before = params_now(gw)
    content = json.dumps(body) if body is not None else None
    r = gw.http.request(method, path, content=content, headers={**headers, "content-type": "application/json"})
    assert r.status_code == 401, r.text
    assert r.headers.get("www-authenticate") == "Bearer"
    assert params_now(gw) == before


def test_reads_need_no_token_and_docs_are_served(stack: Any) -> None:
    gw, _ = stack
    assert gw.http.get("/docs").status_code == 200
    spec = gw.http.get("/openapi.json").json()
    assert {"/goals", "/goals/{goal_id}", "/params", "/health", "/map", "/sim/{op}"} <= set(spec["paths"])
    patch_schema = spec["components"]["schemas"]["ParamsPatch"]
    assert set(patch_schema["properties"]) == {s.name for s in PARAM_SPECS}
    assert patch_schema["additionalProperties"] is False


# ----------------------------------------------------------------------------- params

BAD_PATCHES = [
    ('{"eps": NaN}', "eps"),
    ('{"eps": Infinity}', "eps"),
    ('{"eps": -Infinity}', "eps"),
    ('{"beta": 1e400}', "beta"),
    ('{"eps": 0.4}', "eps"),  # below the range
    ('{"eps": 1.5}', "eps"),  # above
    ('{"control_hz": 0}', "control_hz"),
    ('{"eps": "0.8"}', "eps"),  # wrong type (strict)
    ('{"eps": true}', "eps"),
    ('{"eps": null}', "eps"),
    ('{"q": 1.0}', "q"),  # an int parameter
    ('{"q": 3}', "q"),  # not one of the choices
    ('{"perception": "maybe"}', "perception"),
    ('{"warp_drive": 1}', "warp_drive"),  # unknown field
    ('{"eps": 0.8, "beta": NaN}', "beta"),  # one good, one bad: nothing applied
    ('[1, 2]', "body"),
    ('{"eps": ', "body"),  # not JSON
]


@pytest.mark.parametrize("raw,field", BAD_PATCHES, ids=[r for r, _ in BAD_PATCHES])
def test_bad_patch_is_422_naming_the_field_and_changes_nothing(stack: Any, raw: str, field: str) -> None:
    gw, _ = stack
    before = params_now(gw)
    r = gw.http.patch("/params", content=raw, headers={**AUTH, "content-type": "application/json"})
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert field in [d["field"] for d in detail], detail
    assert all(set(d) == {"field", "error"} for d in detail)
    assert '"input"' not in r.text and "NaN" not in r.text and "maybe" not in r.text  # no echo of the input
    assert params_now(gw) == before


def test_good_patch_is_published_and_served(stack: Any) -> None:
    gw, node = stack
    got: list[dict] = []
    node.subscribe(KEYS.params, "params", got.append)
    before = params_now(gw)
    r = gw.http.patch("/params", json={"eps": 0.9, "perception": "hard", "q": 1}, headers=AUTH)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["version"] == before["version"] + 1
    assert body["params"] == {**before["params"], "eps": 0.9, "perception": "hard", "q": 1}
    Params(**body["params"])  # a valid full set
    msg = wait_until(lambda: next((m for m in got if m["version"] == body["version"]), None), 5, "params on Zenoh")
    assert msg["params"] == body["params"] and msg["epoch"] == body["epoch"]
    assert params_now(gw) == body
    # late joiners: the gateway answers gets on the params key with the same set
    (reply,) = node.get(KEYS.params, "params.get", {}, timeout=2, reply_kind="params")
    assert reply["ok"] is True and reply["version"] == body["version"] and reply["params"] == body["params"]
    # and re-publishes it at 1 Hz
    n = len(got)
    wait_until(lambda: len(got) > n, 3, "1 Hz params re-publish")
    assert got[-1]["version"] == body["version"]
    # an empty patch changes nothing
    assert gw.http.patch("/params", json={}, headers=AUTH).json()["version"] == body["version"]


# ----------------------------------------------------------------------------- goals


def test_goal_without_controller_is_503(stack: Any) -> None:
    gw, _ = stack
    r = gw.http.post("/goals", json={"position": [1.0, 2.0, 0.0]}, headers=AUTH)
    assert r.status_code == 503, r.text
    assert gw.http.get("/goals").json() == [] or all(g["status"] != "pending" for g in gw.http.get("/goals").json())


@pytest.mark.parametrize("goal,field", [
    ({"position": [1.0, 2.0]}, "position"),
    ({"position": [1.0, 2.0, float("nan")]}, "position.2"),
    ({"position": [1.0, 2.0, 0.0], "tolerance": 0.0}, "tolerance"),
    ({"position": [1.0, 2.0, 0.0], "heading": "north"}, "heading"),
    ({"position": [1.0, 2.0, 0.0], "speed": 3}, "speed"),
    ({}, "position"),
])
def test_bad_goal_is_422(stack: Any, goal: dict, field: str) -> None:
    gw, _ = stack
    r = gw.http.post("/goals", content=json.dumps(goal), headers={**AUTH, "content-type": "application/json"})
    assert r.status_code == 422, r.text
    assert field in [d["field"] for d in r.json()["detail"]]


def test_goal_round_trip_with_a_fake_controller(stack: Any) -> None:
    gw, _ = stack
    requests: list[dict] = []
    with ServiceNode("controller", KEYS, zenoh_config(connect=[gw.endpoint]), announce=True) as ctrl:
        def on_goal(body: dict) -> dict:
            requests.append(body)
            if body["op"] == "set" and body["position"][0] > 100:
                raise ValueError("goal outside the map")
            return {"status": "active"} if body["op"] == "set" else {}

        ctrl.queryable(KEYS.ctrl_goal, on_goal, kind="ctrl.goal")
        wait_until(lambda: "controller" in gw.http.get("/health").json()["alive"], 5, "controller alive in /health")

        r = gw.http.post("/goals", json={"position": [1, 2.5, 0.3], "heading": 0.5}, headers=AUTH)
        assert r.status_code == 201, r.text
        gid = r.json()["id"]
        assert r.json()["status"] == "active"
        assert requests[-1] == {"op": "set", "id": gid, "position": [1.0, 2.5, 0.3], "heading": 0.5, "tolerance": 0.2}
        rec = gw.http.get(f"/goals/{gid}").json()
        assert rec["status"] == "active" and rec["position"] == [1.0, 2.5, 0.3]

        ctrl.publish(
            KEYS.ctrl_goal_status, "ctrl.goal_status", {"id": gid, "status": "reached", "reason": "within 0.2 m"}
        )
        rec = wait_until(lambda: (g := gw.http.get(f"/goals/{gid}").json())["status"] == "reached" and g, 5, "reached")
        assert rec["reason"] == "within 0.2 m"

        r = gw.http.post("/goals", json={"position": [0.0, 0.0, 0.0], "tolerance": 0.5}, headers=AUTH)
        gid2 = r.json()["id"]
        r = gw.http.delete(f"/goals/{gid2}", headers=AUTH)
        assert r.status_code == 200 and r.json()["status"] == "canceled"
        assert requests[-1] == {"op": "cancel", "id": gid2}

        r = gw.http.post("/goals", json={"position": [500.0, 0.0, 0.0]}, headers=AUTH)
        assert r.status_code == 409 and "outside the map" in r.text

        assert gw.http.get("/goals/nope").status_code == 404
        assert gw.http.delete("/goals/nope", headers=AUTH).status_code == 404
        # a malformed status message is counted by the gateway, not fatal
        ctrl.publish(KEYS.ctrl_goal_status, "ctrl.goal_status", {"id": gid})
        wait_until(lambda: gw.http.get("/health").json()["bad_messages"].get(KEYS.ctrl_goal_status) == 1, 5,
                   "bad message counted")
    wait_until(lambda: "controller" not in gw.http.get("/health").json()["alive"], 5, "controller gone in /health")


# ----------------------------------------------------------------------------- health, map, sim


def test_health_map_and_sim_control(stack: Any) -> None:
    gw, node = stack
    h = gw.http.get("/health").json()
    assert {"gateway", "router", "tester"} <= set(h["alive"])
    assert h["params_version"] == params_now(gw)["version"]

    assert gw.http.get("/map").status_code == 503
    assert gw.http.post("/sim/reset", headers=AUTH).status_code == 503
    assert gw.http.post("/sim/explode", headers=AUTH).status_code == 422

    with ServiceNode("map_store", KEYS, zenoh_config(connect=[gw.endpoint]), announce=True) as store:
        import numpy as np

        store.queryable(KEYS.map_query, lambda b: {"version": 4, "n_splats": 123, "bounds": np.array([[0.0, 1.0]] * 3)},
                        kind="map.query")
        store.queryable(KEYS.sim_control, lambda b: {"op": b["op"], "paused": b["op"] == "pause"}, kind="sim.control")
        r = gw.http.get("/map")
        assert r.status_code == 200 and r.json() == {
            "ok": True,
            "version": 4,
            "n_splats": 123,
            "bounds": [[0.0, 1.0]] * 3,
        }
        r = gw.http.post("/sim/pause", headers=AUTH)
        assert r.status_code == 200 and r.json() == {"ok": True, "op": "pause", "paused": True}
        store.publish(KEYS.map_version, "map.version", {"version": 4})
        wait_until(lambda: gw.http.get("/health").json()["map_version"] == 4, 5, "map version in /health")


def test_telemetry_websocket(stack: Any) -> None:
    gw, node = stack
    with ws_records(f"ws://127.0.0.1:{gw.port}/telemetry") as records:

        def telemetry_seen() -> bool:
            # publish until the WebSocket client has been registered and a record comes back
            node.publish(KEYS.ctrl_telemetry_slow, "ctrl.telemetry", {"stamp": 7, "h": 0.5, "u": [0.1, float("nan")]})
            return any(r["topic"] == "ctrl.telemetry" for r in records)

        wait_until(telemetry_seen, 5, "telemetry record on the WebSocket", interval=0.05)
        rec = next(r for r in records if r["topic"] == "ctrl.telemetry")
        assert rec["body"] == {"stamp": 7, "h": 0.5, "u": [0.1, None]}  # NaN -> null: valid JSON

        import numpy as np

        for i in range(50):  # decimated to --sim-state-hz (10 Hz): a burst gives one or two
            node.publish(KEYS.sim_state_slow, "sim.state", {"stamp": i, "seq": i, "x": np.arange(6.0)})
        wait_until(lambda: any(r["topic"] == "sim.state" for r in records), 5, "sim state record")
        node.publish(KEYS.ctrl_goal_status, "ctrl.goal_status", {"id": "g-ws", "status": "aborted", "reason": "test"})
        wait_until(lambda: any(r["topic"] == "ctrl.goal_status" for r in records), 5, "goal status record")
        sims = [r for r in records if r["topic"] == "sim.state"]
        assert 1 <= len(sims) <= 3 and sims[0]["body"]["x"] == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]
        assert gw.http.get("/goals/g-ws").json()["status"] == "aborted"
    wait_until(lambda: gw.http.get("/health").json()["ws_clients"] == 0, 5, "WebSocket client gone")


# ----------------------------------------------------------------------------- token and persistence


def test_generated_token_and_persisted_params(tmp_path: Path) -> None:
    params_file = tmp_path / "params.json"
    with router(tmp_path) as endpoint:
        gw = start_gateway(tmp_path, endpoint, "--params-file", str(params_file), token=None, name="gw1")
        try:
            line = next(ln for ln in gw.proc.log().splitlines() if "generated token:" in ln)
            token = line.split("generated token:")[1].strip()
            assert len(token) >= 24
            auth = {"Authorization": f"Bearer {token}"}
            assert gw.http.patch("/params", json={"kd": 3.0}, headers=AUTH).status_code == 401
            r = gw.http.patch("/params", json={"kd": 3.0}, headers=auth)
            assert r.status_code == 200
            saved = r.json()
        finally:
            assert gw.proc.stop() == 0
            gw.http.close()
        assert json.loads(params_file.read_text())["version"] == saved["version"]
        gw = start_gateway(tmp_path, endpoint, "--params-file", str(params_file), name="gw2")
        try:
            now = params_now(gw)
            assert now["version"] == saved["version"] and math.isclose(now["params"]["kd"], 3.0)
        finally:
            assert gw.proc.stop() == 0
            gw.http.close()


def test_health_flags_a_service_acting_on_other_params(stack: Any) -> None:
    """Visible params: the version each service acts on (controller and safety through the
    controller's telemetry, planner through plan.path) is in /health, and a difference from
    the gateway's version is listed as a mismatch."""
    gw, node = stack
    current = params_now(gw)["version"]

    def acting() -> dict:
        node.publish(KEYS.ctrl_telemetry_slow, "ctrl.telemetry",
                     {"stamp": 1, "params_version": current, "safety_params_version": current + 7})
        return gw.http.get("/health").json()["params_acting"]

    got = wait_until(lambda: (a := acting())["services"].get("safety") and a, 5, "params versions in /health")
    assert got["version"] == current
    assert got["services"]["controller"]["version"] == current
    assert got["mismatch"] == ["safety"]
