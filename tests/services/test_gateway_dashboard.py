"""The gateway's dashboard additions against a real gateway process and a real router,
with this test process as a fake map store and EIG service (no browser needed, except
the last test): GET / and /static, GET /map/points (chunked fetch, subsample, colours,
pos_var, cache), and the eig.directions relay on /telemetry."""

from __future__ import annotations

import math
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
