"""The gateway's dashboard additions against a real gateway process and a real router,
with this test process as a fake map store and EIG service (no browser needed, except
the last test): GET / and /static, GET /map/points (chunked fetch, subsample, colours,
pos_var, cache), and the eig.directions relay on /telemetry."""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from shared.maps.splatmap import SH_C0
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode
from tests.cdp import Browser, find_chromium
from tests.gateway_helpers import Gw, start_gateway
from tests.helpers_proc import router, wait_until, ws_records

KEYS = Keys("r0")
N = 2_345
CHUNK = 1000


class FakeStore:
    """Answers map.query summary / chunk for a random map with pos_var, like the map store."""

    def __init__(self) -> None:
        rng = np.random.default_rng(0)
        self.means = rng.uniform(-2, 2, (N, 3)).astype(np.float32)
        self.sh_dc = rng.normal(0, 1, (N, 3)).astype(np.float32)
        self.opacity = rng.normal(0, 2, N).astype(np.float32)
        self.pos_var = rng.uniform(1e-4, 1e-2, N).astype(np.float32)
        self.version = 3
        self.chunk_requests = 0

    def query(self, body: dict) -> dict:
        if body["op"] == "summary":
            return {
                "version": self.version,
                "n_splats": N,
                "bounds_min": self.means.min(0),
                "bounds_max": self.means.max(0),
                "has_pos_var": True,
                "max_chunk_size": CHUNK,
            }
        if body["op"] == "chunk":
            self.chunk_requests += 1
            k, size = int(body["k"]), int(body["chunk_size"])
            sl = slice(k * size, min(N, (k + 1) * size))
            return {"version": self.version, "k": k, "start": k * size, "n_total": N, "chunk_size": size,
                    "n_chunks": math.ceil(N / size), "means": self.means[sl], "sh_dc": self.sh_dc[sl],
                    "opacity_logits": self.opacity[sl], "pos_var": self.pos_var[sl],
                    "quats": np.tile(np.float32([1, 0, 0, 0]), (sl.stop - sl.start, 1)),
                    "log_scales": np.zeros((sl.stop - sl.start, 3), np.float32)}
        raise ValueError(f"op {body['op']!r}")


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Gw, ServiceNode, FakeStore]]:
    log_dir = tmp_path_factory.mktemp("gateway_dashboard")
    with router(log_dir) as endpoint:
        gw = start_gateway(log_dir, endpoint)
        store = FakeStore()
        try:
            with ServiceNode("map_store", KEYS, zenoh_config(connect=[endpoint]), announce=True) as node:
                node.queryable(KEYS.map_query, store.query, kind="map.query")
                yield gw, node, store
        finally:
            gw.http.close()
            assert gw.proc.stop() == 0, gw.proc.log()


def test_dashboard_files_are_served(stack: Any) -> None:
    gw, _, _ = stack
    r = gw.http.get("/")
    assert r.status_code == 200 and "text/html" in r.headers["content-type"]
    assert "static/app.js" in r.text and "http" not in r.text.replace("http-equiv", "")  # no external URL
    for f, kind in (("app.js", "javascript"), ("style.css", "css")):
        r = gw.http.get(f"/static/{f}")
        assert r.status_code == 200 and kind in r.headers["content-type"]
    assert "/" not in gw.http.get("/openapi.json").json()["paths"]  # the page is not part of the API


def test_map_points_subsample_colours_and_cache(stack: Any) -> None:
    gw, _, store = stack
    r = gw.http.get("/map/points", params={"max": 500})
    assert r.status_code == 200, r.text
    b = r.json()
    stride = math.ceil(N / 500)
    idx = np.arange(0, N, stride)
    assert b["stride"] == stride and b["n"] == len(idx) <= 500 and b["n_total"] == N and b["version"] == 3
    assert b["has_pos_var"] and len(b["pos_var"]) == b["n"]
    xyz = np.array(b["xyz"]).reshape(-1, 3)
    order = np.argsort(store.means[idx, 2], kind="stable")
    np.testing.assert_allclose(xyz, store.means[idx][order], atol=1e-4)
    rgb = np.clip(0.5 + SH_C0 * store.sh_dc[idx][order].astype(np.float64), 0, 1) * 255
    np.testing.assert_allclose(np.array(b["rgb"]).reshape(-1, 3), rgb, atol=0.51)
    np.testing.assert_allclose(b["pos_var"], store.pos_var[idx][order], rtol=1e-3)
    n_req = store.chunk_requests
    assert n_req == math.ceil(N / CHUNK)
    assert gw.http.get("/map/points", params={"max": 500}).json() == b  # cached per version
    assert store.chunk_requests == n_req
    assert gw.http.get("/map/points", params={"max": 0}).status_code == 422
    assert gw.http.get("/map/points", params={"max": 10**7}).status_code == 422
    full = gw.http.get("/map/points").json()  # default max 20000 > N: every splat
    assert full["n"] == N and full["stride"] == 1


def test_eig_directions_relay_keeps_small_fields(stack: Any) -> None:
    gw, node, _ = stack
    with ws_records(f"ws://127.0.0.1:{gw.port}/telemetry") as records:
        body = {"stamp": 5, "map_version": 3, "d_pi": np.array([1.0, 0.0, 0.0]), "nbv_position": [0.5, 0.5, 0.6],
                "mask": np.ones(1000, dtype=bool), "timings_ms": {"eig": 1.5}}

        def seen() -> bool:
            node.publish(KEYS.eig_directions, "eig.directions", body)
            return any(r["topic"] == "eig.directions" for r in records)

        wait_until(seen, 5, "eig.directions on the WebSocket", interval=0.05)
    rec = next(r for r in records if r["topic"] == "eig.directions")["body"]
    assert rec == {"stamp": 5, "map_version": 3, "d_pi": [1.0, 0.0, 0.0], "nbv_position": [0.5, 0.5, 0.6],
                   "timings_ms": {"eig": 1.5}}


@pytest.mark.skipif(find_chromium() is None, reason="no Chromium found (apt-get install -y chromium)")
def test_page_draws_pos_var_and_nbv(stack: Any, tmp_path) -> None:
    gw, node, _ = stack
    with Browser(find_chromium(), log_path=tmp_path / "chromium.log") as b:
        b.navigate(gw.url + "/")
        b.wait_for("dashboard.state.map && dashboard.state.map.n > 0", 20, "map points in the page")
        assert b.eval("document.getElementById('map-info').textContent").endswith("colour: log10 pos_var")
        b.wait_for("dashboard.state.ws === 'open'", 10, "the WebSocket open")

        def nbv_seen() -> bool:
            node.publish(KEYS.eig_directions, "eig.directions",
                         {"stamp": 1, "map_version": 3, "d_pi": [0.0, 1.0, 0.0], "n_masked": 12, "eig": 0.5,
                          "nbv_position": [1.0, -1.0, 0.6], "nbv_yaw": 0.3})
            return bool(b.eval("dashboard.state.nbv !== null"))

        wait_until(nbv_seen, 10, "the NBV in the page", interval=0.2)
        assert b.eval("dashboard.state.nbv.position") == [1.0, -1.0, 0.6]
        b.wait_for("dashboard.state.mapDraws > 1", 5, "a redraw")
        assert b.console_errors() == []


@pytest.mark.skipif(find_chromium() is None, reason="no Chromium found (apt-get install -y chromium)")
def test_page_links_the_rerun_live_view(stack: Any, tmp_path) -> None:
    """A (fake) live recorder whose status carries a web_url: GET /recorder relays it and the
    page shows the "rerun live view" link to it."""
    gw, _, _ = stack
    url = "http://127.0.0.1:9/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A10%2Fproxy"
    with ServiceNode("recorder", KEYS, zenoh_config(connect=[gw.endpoint]), announce=True) as rec:
        rec.queryable(KEYS.recorder_status, lambda _b: {"path": "/tmp/run.rrd", "web_url": url, "grpc_url": None,
                                                       "web_error": None}, kind="recorder.status")
        wait_until(lambda: gw.http.get("/recorder").status_code == 200, 10, "GET /recorder")
        assert gw.http.get("/recorder").json()["web_url"] == url
        with Browser(find_chromium(), log_path=tmp_path / "chromium.log") as b:
            b.navigate(gw.url + "/")
            b.wait_for("!document.getElementById('rerun-live').hidden", 15, "the rerun live view link")
            assert b.eval("document.getElementById('rerun-live').getAttribute('href')") == url
            assert b.eval("document.getElementById('recorder-path').textContent") == "/tmp/run.rrd"
            assert b.console_errors() == []


@pytest.mark.skipif(find_chromium() is None, reason="no Chromium found (apt-get install -y chromium)")
def test_page_draws_the_plan_and_the_trapped_banner(stack: Any, tmp_path) -> None:
    """plan.path records draw the route (newer versions replace it, older ones are ignored) and
    a reload keeps it (GET /plan) with the last goal (GET /goals); the banner shows a run of
    safety_infeasible ticks (not a short one), h_s < 0, no progress and an unreachable goal
    with its reason, and clears when each condition clears."""
    gw, node, _ = stack
    gid = "plan-goal-1"
    line = [[-1.0 + 0.05 * i, 0.02 * i, 0.6] for i in range(41)]  # 5 cm samples: the gateway keeps every 4th

    def plan(version: int, points: list, goal: str = gid) -> dict:
        look = {"viewpoint": [0.5, 0.5, 0.6], "yaw": 0.5, "n_looks": 3, "hold_s": 4.0}  # v2: a look (issue 32)
        return {"goal_id": goal, "plan_version": version, "map_version": 3, "params_version": 1, "ok": True,
                "reason": "", "detail": "", "points": np.asarray(points),
                **({"plan_kind": "look_then_pass", "decision": "the passage is expected to open after 3 views",
                    "viewpoint": look["viewpoint"], "look": look} if version == 2 else {"plan_kind": "direct"})}

    stamp = 0
    t_wall = 1.0e9  # the page's sample clock is the telemetry's t_wall: 50 Hz ticks, published without waiting

    def ticks(n: int, status: str = "ok", h_s: float = 0.2, x: tuple = (0.0, 0.0, 0.6, 0.0, 0.0, 0.0)) -> int:
        nonlocal stamp, t_wall
        for _ in range(n):
            stamp += 1
            t_wall += 0.02
            node.publish(KEYS.ctrl_telemetry_slow, "ctrl.telemetry",
                         {"stamp": stamp, "t_wall": t_wall, "x": list(x), "status": status, "h_s": h_s, "psi1": h_s,
                          "goal_id": gid, "goal_status": "active", "plan_version": 2})
        return stamp

    def banner() -> tuple[bool, str, str]:
        return tuple(b.eval("[document.getElementById('alert-banner').hidden, "
                            "document.getElementById('alert-banner').dataset.kinds || '', "
                            "document.getElementById('alert-text').textContent]"))

    with Browser(find_chromium(), log_path=tmp_path / "chromium.log") as b:
        b.navigate(gw.url + "/")
        b.wait_for("dashboard.state.ws === 'open'", 10, "the WebSocket open")
        assert b.eval("dashboard.state.plan") is None and banner()[0]

        # a plan.path record draws the route
        def plan_seen() -> bool:
            node.publish(KEYS.plan_path, "plan.path", plan(1, line))
            return bool(b.eval("dashboard.state.plan !== null"))

        wait_until(plan_seen, 10, "the plan in the page", interval=0.2)
        served = gw.http.get("/plan").json()
        assert b.eval("dashboard.state.plan.plan_version") == 1
        assert b.eval("dashboard.state.plan.points") == served["points"] and len(served["points"]) == 11
        b.wait_for("document.getElementById('plan-info').textContent.startsWith('plan v1')", 5, "plan v1 shown")

        # a newer version replaces it; an older one is ignored
        line2 = [[p[0], -p[1], p[2]] for p in line]
        # (published until seen, as v1 above: a plan record is best effort on the bus; a page that missed
        # one catches up from GET /plan when telemetry names a newer plan_version)
        def v2_seen() -> bool:
            node.publish(KEYS.plan_path, "plan.path", plan(2, line2))
            return bool(b.eval("dashboard.state.plan.plan_version === 2"))

        wait_until(v2_seen, 10, "plan v2 in the page", interval=0.2)
        decided = "[dashboard.state.plan.plan_kind, dashboard.state.plan.viewpoint, dashboard.state.plan.look_yaw]"
        assert b.eval(decided) == ["look_then_pass", [0.5, 0.5, 0.6], 0.5]
        b.wait_for("document.getElementById('plan-info').textContent.includes('look_then_pass | the passage is "
                   "expected to open after 3 views')", 5, "the decision shown")
        n = b.eval("dashboard.state.wsRecords")
        node.publish(KEYS.plan_path, "plan.path", plan(1, line))
        b.wait_for(f"dashboard.state.wsRecords > {n}", 5, "the old plan record")
        assert b.eval("dashboard.state.plan.plan_version") == 2
        assert b.eval("dashboard.state.plan.points") == [line2[i] for i in (*range(0, 40, 4), 40)]
        node.publish(KEYS.plan_path, "plan.path", plan(2, line2))  # GET /plan serves the newest record received
        wait_until(lambda: gw.http.get("/plan").json()["plan_version"] == 2, 5, "GET /plan at v2 again")

        # a reload keeps the plan (GET /plan) and the goal (GET /goals)
        node.publish(KEYS.ctrl_goal_status, "ctrl.goal_status",
                     {"id": gid, "status": "active", "reason": "", "position": [1.0, 1.0, 0.6], "tolerance": 0.2})
        wait_until(lambda: gw.http.get(f"/goals/{gid}").status_code == 200, 5, "the goal in the gateway")
        b.navigate(gw.url + "/")
        b.wait_for("dashboard.state.plan && dashboard.state.plan.plan_version === 2", 10, "the plan after a reload")
        b.wait_for(f"dashboard.state.goal && dashboard.state.goal.id === '{gid}'", 10, "the goal after a reload")
        assert b.eval("dashboard.state.plan.ended") is None
        assert b.eval("dashboard.state.plan.points") == gw.http.get("/plan").json()["points"]
        b.wait_for("dashboard.state.ws === 'open'", 10, "the WebSocket open again")
        b.wait_for("document.getElementById('plan-info').textContent.startsWith('plan v2')", 5, "plan v2 shown")

        # 0.5 s of safety_infeasible: no banner; 2 s of it: the banner names it; 2 s of ok: it clears
        n = ticks(25, "safety_infeasible")
        b.wait_for(f"dashboard.state.telemetryCount >= {n}", 10, "the short run")
        b.eval("dashboard.evaluateAlerts()")
        assert banner()[0], banner()
        n = ticks(75, "safety_infeasible")
        b.wait_for(f"dashboard.state.telemetryCount >= {n}", 10, "the long run")
        b.wait_for("!document.getElementById('alert-banner').hidden", 5, "the banner")
        hidden, kinds, text = banner()
        assert kinds == "status" and "safety_infeasible" in text, (kinds, text)
        n = ticks(110, "ok")
        b.wait_for(f"dashboard.state.telemetryCount >= {n}", 10, "the ok run")
        b.wait_for("document.getElementById('alert-banner').hidden", 5, "the banner cleared")

        # below h_s = 0
        ticks(3, "ok", h_s=-0.02)
        b.wait_for("document.getElementById('alert-banner').dataset.kinds === 'h_s'", 5, "the h_s banner")
        assert "h_s = -0.020" in banner()[2]
        ticks(3, "ok", h_s=0.1)
        b.wait_for("document.getElementById('alert-banner').hidden", 5, "the h_s banner cleared")

        # no progress towards the active goal (threshold shortened for the test), then progress
        # (the gateway's record of a goal it did not send has no position: the controller's status has it)
        node.publish(KEYS.ctrl_goal_status, "ctrl.goal_status",
                     {"id": gid, "status": "active", "reason": "", "position": [1.0, 1.0, 0.6], "tolerance": 0.2})
        b.wait_for("dashboard.state.goal.position !== null", 5, "the goal's position")
        b.eval("dashboard.config.noProgressS = 1.0")
        ticks(70)
        b.wait_for("document.getElementById('alert-banner').dataset.kinds === 'no_progress'", 5, "no progress")
        ticks(3, x=(0.5, 0.5, 0.6, 0.0, 0.0, 0.0))
        b.wait_for("document.getElementById('alert-banner').hidden", 5, "the no-progress banner cleared")

        # the goal turns unreachable: the banner and the goal line give the reason; the plan is marked
        reason = "no path: the goal is in an enclosed pocket"
        node.publish(KEYS.ctrl_goal_status, "ctrl.goal_status", {"id": gid, "status": "unreachable", "reason": reason})
        b.wait_for("document.getElementById('alert-banner').dataset.kinds === 'unreachable'", 5, "unreachable")
        assert reason in banner()[2]
        b.wait_for(f"document.getElementById('goal-status').textContent.includes({reason!r})", 5, "the reason")
        assert "unreachable" in b.eval("document.getElementById('goal-status').textContent")
        assert b.eval("dashboard.state.plan.ended") == "unreachable"

        # a new goal clears it: planning is shown, the old plan is marked replaced, then its own plan drawn
        node.publish(KEYS.ctrl_goal_status, "ctrl.goal_status",
                     {"id": "plan-goal-2", "status": "planning", "reason": "", "position": [0.5, -1.0, 0.6]})
        b.wait_for("document.getElementById('goal-status').textContent.includes('planning')", 5, "planning shown")
        b.wait_for("document.getElementById('alert-banner').hidden", 5, "the banner cleared by a new goal")
        assert b.eval("dashboard.state.plan.ended") == "replaced"
        node.publish(KEYS.plan_path, "plan.path", plan(3, line2, goal="plan-goal-2"))
        b.wait_for("dashboard.state.plan.plan_version === 3 && dashboard.state.plan.ended === null", 5, "plan v3")
        n = ticks(3)  # late ticks of the replaced goal do not bring it back
        b.wait_for(f"dashboard.state.telemetryCount >= {n}", 5, "the late ticks")
        assert b.eval("dashboard.state.goal.id") == "plan-goal-2"
        b.wait_for("dashboard.state.mapDraws > 2", 5, "a redraw")
        b.screenshot(tmp_path / "plan.png")
        assert b.console_errors() == []


@pytest.mark.skipif(find_chromium() is None, reason="no Chromium found (apt-get install -y chromium)")
def test_page_health_panel_shows_heartbeats_and_a_stall(stack: Any, tmp_path) -> None:
    """The health panel (issue 14): each service's heartbeat (alive, its age, counters) from
    GET /health's `heartbeats`; a fake safety service that answers every sim.state is not
    stalled, and is flagged STALL (by the graph's rule: sim/state arriving, no safety/terms for
    0.8 s) once it stops answering while the states keep coming; it clears when it answers again."""
    gw, _, _ = stack
    cfg = zenoh_config(connect=[gw.endpoint])
    stop_terms = [False]
    seq = [0]
    with ServiceNode("simulator", KEYS, cfg, announce=True) as sim, \
            ServiceNode("safety", KEYS, cfg, announce=True) as safety:
        def tick() -> None:
            seq[0] += 1
            sim.publish(KEYS.sim_state, "sim.state", {"stamp": seq[0], "seq": seq[0], "x": np.zeros(6)})
            if not stop_terms[0]:
                safety.publish(KEYS.safety_terms, "safety.terms",
                               {"stamp": seq[0], "map_version": 3, "h": 0.5, "row_A": np.zeros(3), "row_b": 0.0,
                                "psi1": 0.5, "rho_min": 0.1, "compute_ms": 0.1})

        def heartbeats() -> dict:
            return dict(gw.http.get("/health").json().get("heartbeats") or {})

        with Browser(find_chromium(), log_path=tmp_path / "chromium.log") as b:
            b.navigate(gw.url + "/")
            t_end = [0.0]

            def running(cond: str, timeout: float, what: str) -> None:
                t_end[0] = time.monotonic() + timeout
                while time.monotonic() < t_end[0]:
                    tick()
                    if b.eval(cond):
                        return
                    time.sleep(0.02)
                raise AssertionError(f"timed out: {what}")

            row = "document.querySelector('#health li[data-service=\"safety\"]')"
            running(f"!!{row} && {row}.dataset.alive === '1' && {row}.dataset.hbAge !== undefined", 15,
                    "the safety row with its heartbeat")
            for _ in range(50):  # 1 s of states and terms: both show in the heartbeats
                tick()
                time.sleep(0.02)
            hb = heartbeats()
            assert {"safety", "simulator", "map_store"} <= set(hb), hb
            assert hb["safety"]["alive"] and not hb["safety"]["stalled"], (hb["safety"], hb["simulator"])
            assert hb["safety"]["heartbeat_age_s"] < 1.0 and hb["safety"]["sent"].get("safety/terms", 0) > 0, hb
            assert hb["safety"]["rule"] == {"input": "sim/state", "output": "safety/terms", "after_s": 0.8}
            text = b.eval(f"{row}.textContent")
            assert "hb " in text and "out " in text and "STALL" not in text, text
            assert b.eval(f"{row}.dataset.stalled") == "0"

            stop_terms[0] = True  # the states keep coming, no terms: a stall
            running(f"{row}.dataset.stalled === '1'", 10, "the safety row flagged STALL")
            hb = heartbeats()["safety"]
            assert hb["stalled"] and "no safety/terms" in hb["stall_reason"], hb
            assert "STALL" in b.eval(f"{row}.textContent")
            assert "safety" in b.eval("document.getElementById('health-stalled').textContent")
            assert b.eval("document.querySelector('#health li[data-service=\"simulator\"]').dataset.stalled") == "0"

            stop_terms[0] = False
            running(f"{row}.dataset.stalled === '0'", 10, "the stall cleared")
            b.screenshot(tmp_path / "health.png")
            assert b.console_errors() == []
