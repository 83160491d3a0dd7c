"""The recorder: real processes (router, map store on the tiny scene, recorder) fed by a test
publisher; after SIGINT the .rrd is complete, verifies with the rerun CLI and holds the
expected entities, row counts and the default blueprint."""

import collections
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from services.recorder.entities import splat_colors, subsample_index
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode
from tests.helpers_proc import python_module, router, start_process, wait_until

N = 60  # states and telemetry messages published
TINY_SPLATS = 1708


# ---------------------------------------------------------------------------- pure helpers


@pytest.mark.parametrize("n, max_n", [(10, 100), (100, 100), (1000, 37)])
def test_subsample_index(n, max_n):
    idx = subsample_index(n, max_n)
    assert len(idx) == min(n, max_n)
    assert len(np.unique(idx)) == len(idx) and np.all(np.diff(idx) > 0)
    assert idx.min() >= 0 and idx.max() < n
    np.testing.assert_array_equal(idx, subsample_index(n, max_n))  # the same subset each time


def test_splat_colors_rgb_and_uncertainty():
    dc = np.array([[0.0, 0.0, 0.0], [10.0, -10.0, 0.0]])
    rgb, mode = splat_colors(dc, None, "auto")
    assert mode == "rgb" and rgb.dtype == np.uint8
    np.testing.assert_array_equal(rgb, [[127, 127, 127], [255, 0, 127]])
    var = np.array([0.0, 1e-4, 4e-4, 4e-4])
    col, mode = splat_colors(np.zeros((4, 3)), var, "auto")
    assert mode == "uncertainty"
    assert tuple(col[0]) == (68, 1, 84) and tuple(col[-1]) == (253, 231, 37)  # ramp ends
    assert splat_colors(np.zeros((4, 3)), var, "rgb")[1] == "rgb"
    with pytest.raises(ValueError, match="pos_var"):
        splat_colors(dc, None, "uncertainty")


# ---------------------------------------------------------------------------- processes


def _recorder_status(node: ServiceNode) -> dict | None:
    """The recorder's status once it answers with ok, else None."""
    got = node.get(node.keys.recorder_status, "recorder.status", {}, timeout=1.0)
    return got[0] if got and got[0].get("ok") else None


def _rows_by_entity(path: Path) -> tuple[collections.Counter, list]:
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    rows: collections.Counter = collections.Counter()
    for chunk in reader.stream():
        if not chunk.is_static:  # temporal rows only (the robot's style is logged once, static)
            rows[chunk.entity_path] += chunk.num_rows
    return rows, reader.blueprints()


def _splat_count(path: Path) -> int:
    from rerun.chunk import RrdReader

    n = 0
    for chunk in RrdReader(path).stream():
        if chunk.entity_path == "/world/splats":
            batch = chunk.to_record_batch()
            col = [c for c in batch.schema.names if c.endswith("positions")][0]
            n += sum(len(v) for v in batch.column(col).to_pylist() if v is not None)
    return n


def _texts(path: Path, entity: str) -> list[str]:
    from rerun.chunk import RrdReader

    out = []
    for chunk in RrdReader(path).stream():
        if chunk.entity_path == entity:
            batch = chunk.to_record_batch()
            col = [c for c in batch.schema.names if c.endswith(":Text") or c.endswith("text")][0]
            out += [str(v[0] if isinstance(v, list) else v) for v in batch.column(col).to_pylist() if v is not None]
    return out


def test_recorder_writes_a_readable_rrd(tmp_path):
    out = tmp_path / "rec" / "run.rrd"
    with router(tmp_path) as ep, \
            start_process(python_module("services.map_store", "--connect", ep, "--scene", "tiny", "--pos-var", "1e-4"),
                          tmp_path / "map_store.log") as store, \
            start_process(python_module("services.recorder", "--connect", ep, "--robot", "r0", "--out", str(out),
                                          "--traj-step", "0.015"),
                          tmp_path / "recorder.log") as rec:
        store.wait_for_log("ready", timeout=60)
        rec.wait_for_log("recorder: ready", timeout=30)
        with ServiceNode("test", Keys("r0"), zenoh_config(connect=[ep])) as node:
            k = node.keys

            wait_until(lambda: (s := _recorder_status(node)) and s["map_version"] is not None, 30, "the map logged")
            goal = [1.0, 0.5, 0.6]
            node.publish(k.ctrl_goal_status, "ctrl.goal_status",
                         {"id": "g1", "status": "active", "reason": "", "position": goal, "tolerance": 0.2})
            for i in range(1, N + 1):
                p = np.array([-1.2 + 0.01 * i, 0.0, 0.6])
                x = np.concatenate([p, [0.5, 0.0, 0.0]])
                node.publish(k.sim_state, "sim.state", {"stamp": i, "seq": i, "t": 0.02 * i, "x": x,
                                                        "position": p.tolist()})
                node.publish(k.ctrl_telemetry, "ctrl.telemetry", {
                    "stamp": i, "t_state": 0.02 * i, "x": x, "h_s": 0.5 - 0.001 * i, "h_pi": 0.1, "h_eta": None,
                    "delta_pi": 0.0, "delta_eta": 0.0, "lambda_s": 0.0, "qp_ms": 0.05, "latency_ms": 1.0,
                    "status": "ok" if i < N // 2 else "brake_no_safety"})
                if i % 20 == 0:
                    node.publish(k.eig_directions, "eig.directions",
                                 {"stamp": i, "map_version": 1, "d_pi": np.array([0.0, 1.0, 0.0]),
                                  "d_eta": np.array([1.0, 0.0, 0.0]), "grad_norm": 1.0})
            node.publish(k.plan_path, "plan.path", {  # a look-then-pass route (issue 32 item 4)
                "goal_id": "g1", "plan_version": 1, "ok": True, "points": np.array([[-1.2, 0, 0.6], [0.0, 0.5, 0.6]]),
                "plan_kind": "look_then_pass", "decision": "the passage is expected to open after 3 views",
                "viewpoint": [0.0, 0.5, 0.6], "look": {"viewpoint": [0.0, 0.5, 0.6], "yaw": 0.5, "n_looks": 3,
                                                        "hold_s": 4.0}})
            node.publish(k.ctrl_goal_status, "ctrl.goal_status",
                         {"id": "g1", "status": "reached", "reason": "within 0.2 m", "position": goal,
                          "tolerance": 0.2})
            s = wait_until(lambda: (s := _recorder_status(node)) and s["logged"]["ctrl.telemetry"] == N
                           and s["logged"]["sim.state"] == N and s["logged"]["ctrl.goal_status"] == 2
                           and s["logged"]["eig.directions"] == N // 20 and s["logged"]["plan.path"] == 1 and s, 30,
                           "every message logged")
            assert s["errors"] == 0 and s["path"] == str(out.resolve())
            assert s["n_splats_logged"] == TINY_SPLATS
        assert rec.stop() == 0
        assert "recorder: wrote" in rec.log()

    verify = subprocess.run([str(Path(sys.executable).parent / "rerun"), "rrd", "verify", str(out)],
                            capture_output=True, text=True, timeout=60)
    assert verify.returncode == 0, verify.stdout + verify.stderr
    rows, blueprints = _rows_by_entity(out)
    assert blueprints, "no default blueprint in the file"
    assert rows["/world/robot"] == N
    assert rows["/barrier/h_s"] == N and rows["/barrier/h_pi"] == N
    assert rows["/barrier/h_eta"] == 0  # None values are not logged
    for name in ("delta_pi", "delta_eta", "lambda_s", "qp_ms"):
        assert rows[f"/qp/{name}"] == N
    assert rows["/timing/latency_ms"] == N
    assert rows["/ctrl/status"] == 2  # logged when it changes: ok, then brake_no_safety
    assert rows["/world/goal"] == 2 and rows["/events/goal"] == 2
    assert rows["/world/plan"] == 1 and rows["/events/plan"] == 1 and rows["/world/viewpoint"] == 1
    assert "look_then_pass: the passage is expected to open after 3 views" in _texts(out, "/events/plan")[0]
    assert rows["/world/eig/d_pi"] == N // 20 and rows["/world/eig/d_eta"] == N // 20
    # 0.01 m steps with a 0.02 m trajectory step: every other state, one segment of 200 points
    assert rows["/world/trajectory/00000"] == (N + 1) // 2 - 1
    assert rows["/world/splats"] >= 1 and rows["/events/map"] == rows["/world/splats"]
    assert _splat_count(out) == TINY_SPLATS * rows["/world/splats"]


# ---------------------------------------------------------------------------- the live view


def _listening_addresses(port: int) -> set[str]:
    """Local addresses (hex, as /proc/net/tcp{,6} write them) with a socket listening on `port`."""
    found = set()
    for name in ("/proc/net/tcp", "/proc/net/tcp6"):
        p = Path(name)
        if not p.exists():
            continue
        for line in p.read_text().splitlines()[1:]:
            fields = line.split()
            addr, _, hex_port = fields[1].partition(":")
            if fields[3] == "0A" and int(hex_port, 16) == port:  # 0A: LISTEN
                found.add(addr)
    return found


def test_recorder_serves_a_live_web_viewer(tmp_path):
    """--serve-web: the .rrd is still written, the wheel's web viewer answers on loopback
    only, its URL is in recorder.status and relayed by the gateway's GET /recorder, and
    the viewer goes away with the recorder."""
    import httpx

    from shared.osutil import free_port
    from tests.gateway_helpers import start_gateway

    out = tmp_path / "run.rrd"
    web_port, grpc_port = free_port(), free_port()
    with router(tmp_path) as ep, \
            start_process(python_module("services.map_store", "--connect", ep, "--scene", "tiny"),
                          tmp_path / "map_store.log") as store, \
            start_process(python_module("services.recorder", "--connect", ep, "--robot", "r0", "--out", str(out),
                                          "--serve-web", str(web_port), "--grpc-port", str(grpc_port)),
                          tmp_path / "recorder.log") as rec:
        gw = start_gateway(tmp_path, ep)
        try:
            store.wait_for_log("ready", timeout=60)
            rec.wait_for_log("recorder: ready", timeout=30)
            with ServiceNode("test", Keys("r0"), zenoh_config(connect=[ep])) as node:
                k = node.keys

                s = wait_until(
                    lambda: (s := _recorder_status(node)) and s["map_version"] is not None and s, 30, "the map logged"
                )
                assert s["web_url"] == (f"http://127.0.0.1:{web_port}/?url="
                                        f"rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc_port}%2Fproxy"), s
                assert s["grpc_url"] == f"rerun+http://127.0.0.1:{grpc_port}/proxy" and s["web_error"] is None
                page = wait_until(lambda: _get_or_none(httpx, s["web_url"]), 20, "the web viewer page")
                assert page.status_code == 200 and "text/html" in page.headers["content-type"]
                assert "<html" in page.text.lower()
                if Path("/proc/net/tcp").exists():  # both listen on 127.0.0.1 only
                    assert _listening_addresses(web_port) == {"0100007F"}
                    assert _listening_addresses(grpc_port) == {"0100007F"}
                relayed = gw.http.get("/recorder")
                assert relayed.status_code == 200 and relayed.json()["web_url"] == s["web_url"]
                for i in range(1, 11):
                    p = [0.1 * i, 0.0, 0.6]
                    node.publish(
                        k.sim_state,
                        "sim.state",
                        {"stamp": i, "seq": i, "t": 0.02 * i, "x": np.array(p + [0.0, 0.0, 0.0]), "position": p},
                    )
                wait_until(
                    lambda: (s := _recorder_status(node)) and s["logged"]["sim.state"] == 10, 30, "the states logged"
                )
            assert rec.stop() == 0
            assert "recorder: wrote" in rec.log()
            assert _get_or_none(httpx, s["web_url"]) is None  # the viewer stopped with the recorder
            assert not _listening_addresses(web_port)
            r = gw.http.get("/recorder")
            assert r.status_code == 503, r.text
        finally:
            gw.http.close()
            gw.proc.stop()
    verify = subprocess.run([str(Path(sys.executable).parent / "rerun"), "rrd", "verify", str(out)],
                            capture_output=True, text=True, timeout=60)
    assert verify.returncode == 0, verify.stdout + verify.stderr
    rows, blueprints = _rows_by_entity(out)
    assert blueprints, "no default blueprint in the file"
    assert rows["/world/robot"] == 10 and rows["/world/splats"] >= 1


def _get_or_none(httpx, url: str):
    try:
        return httpx.get(url, timeout=2.0)
    except httpx.HTTPError:
        return None
