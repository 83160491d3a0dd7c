"""MCAP recordings beside the .rrd (issue 30 item 5): the recorder with --mcap on writes the ROS 2
topic set as rosbag2 directories with MCAP storage, one per segment. Each closed bag is read back by
its own ecosystem's readers: the mcap reader with CRC checks, mcap_ros2's decoder, and rosbags'
rosbag2 Reader (metadata.yaml). After a kill -9 of the recorder the closed bags still read; only
the open one is incomplete."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags", reason="the [ros] extra is not installed")
mcap_reader = pytest.importorskip("mcap.reader", reason="the [ros] extra is not installed")
mcap_ros2_decoder = pytest.importorskip("mcap_ros2.decoder", reason="the [ros] extra is not installed")

from rosbags.rosbag2 import Reader  # noqa: E402

from shared.ros import messages as rm  # noqa: E402
from shared.ros import views  # noqa: E402
from shared.wire.config import zenoh_config  # noqa: E402
from shared.wire.keys import Keys  # noqa: E402
from shared.wire.node import ServiceNode  # noqa: E402
from tests.helpers_proc import python_module, router, start_process  # noqa: E402

TOPICS = {"/r0/odom": "nav_msgs/msg/Odometry", "/tf": "tf2_msgs/msg/TFMessage", "/r0/plan": "nav_msgs/msg/Path",
          "/r0/diagnostics": "diagnostic_msgs/msg/DiagnosticArray", "/r0/splat_map": "sensor_msgs/msg/PointCloud2",
          "/r0/markers": "visualization_msgs/msg/MarkerArray"}


def _closed(parent: Path) -> list[Path]:
    return sorted(p for p in parent.glob("run.bag*") if (p / "metadata.yaml").exists())


def read_mcap(path: Path) -> dict[str, list]:
    """{topic: [decoded message]} with every CRC checked (mcap) and decoded by mcap_ros2."""
    got: dict[str, list] = {}
    with path.open("rb") as f:
        reader = mcap_reader.make_reader(f, validate_crcs=True,
                                         decoder_factories=[mcap_ros2_decoder.DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None  # a footer and a summary: closed
        for schema, channel, _message, decoded in reader.iter_decoded_messages():
            assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
            assert schema.name == TOPICS[channel.topic]
            got.setdefault(channel.topic, []).append(decoded)
    return got


def read_rosbag2(bag: Path) -> dict[str, list]:
    got: dict[str, list] = {}
    assert "storage_identifier: mcap" in (bag / "metadata.yaml").read_text()
    with Reader(bag) as reader:
        for conn, _t, raw in reader.messages():
            got.setdefault(conn.topic, []).append(rm.TYPESTORE.deserialize_cdr(raw, conn.msgtype))
        qos = {c.topic: c.ext.offered_qos_profiles for c in reader.connections}
    assert qos["/r0/splat_map"][0].durability.name == "TRANSIENT_LOCAL"  # `ros2 bag play` offers it so
    assert qos["/r0/odom"][0].reliability.name == "BEST_EFFORT"
    return got


def test_bags_read_back_and_survive_a_kill(tmp_path: Path) -> None:
    out = tmp_path / "rec" / "run.rrd"
    sent: list[np.ndarray] = []
    with router(tmp_path) as ep, \
            start_process(python_module("services.map_store", "--connect", ep, "--scene", "tiny"),
                          tmp_path / "map_store.log") as store, \
            start_process(python_module("services.recorder", "--connect", ep, "--robot", "r0", "--out", str(out),
                                        "--segment-s", "1.5", "--mcap", "on", "--cloud-budget", "500"),
                          tmp_path / "recorder.log") as rec:
        store.wait_for_log("ready", timeout=60)
        rec.wait_for_log("recorder: ready", timeout=30)
        with ServiceNode("test", Keys("r0"), zenoh_config(connect=[ep])) as node:
            t0 = time.monotonic()
            i = 0
            while time.monotonic() - t0 < 5.0 or len(_closed(out.parent)) < 2:
                assert time.monotonic() - t0 < 30, "no two closed bags in 30 s"
                i += 1
                x = np.array([-1.2 + 0.001 * i, 0.0, 0.6, 0.05, 0.0, 0.0])
                sent.append(x)
                node.publish(node.keys.sim_state, "sim.state", {
                    "stamp": i, "seq": i, "t": 0.02 * i, "t_wall": time.time(), "x": x, "model": "double_integrator",
                    "position": x[:3].tolist(), "u": np.zeros(3), "braking": False})
                if i % 25 == 1:
                    node.publish(node.keys.ctrl_telemetry, "ctrl.telemetry", {"stamp": i, "status": "ok", "h_s": 0.4,
                                                                              "plan_kind": "look_then_pass",
                                                                              "look_hold": True})
                if i == 5:
                    node.publish(node.keys.plan_path, "plan.path", {
                        "goal_id": "g1", "plan_version": 1, "ok": True,
                        "points": np.array([[-1.2, 0.0, 0.6], [0.0, 0.5, 0.6], [1.0, 1.0, 0.6]]),
                        "plan_kind": "look_then_pass", "decision": "the passage is expected to open after 3 views",
                        "viewpoint": [1.0, 1.0, 0.6]})
                time.sleep(0.02)
            os.kill(rec.pid, signal.SIGKILL)
            rec.popen.wait(10)
    bags = _closed(out.parent)
    assert len(bags) >= 2, sorted(out.parent.iterdir())
    open_bags = [p for p in out.parent.glob("run.bag*") if p not in bags]
    assert len(open_bags) <= 1  # the kill lost at most the open bag
    xs = {round(float(x[0]), 6) for x in sent}
    for bag in bags:
        by_mcap = read_mcap(bag / f"{bag.name}.mcap")
        by_rosbags = read_rosbag2(bag)
        assert set(by_mcap) == set(by_rosbags)
        assert {"/r0/odom", "/tf", "/r0/markers", "/r0/splat_map", "/r0/plan"} <= set(by_mcap), (bag, set(by_mcap))
        assert len(by_mcap["/r0/splat_map"]) == 1  # once per bag, the first thing in it
        cloud = by_rosbags["/r0/splat_map"][0]
        assert 0 < cloud.width <= 500 and [f.name for f in cloud.fields][:4] == ["x", "y", "z", "opacity"]
        assert len(by_mcap["/r0/odom"]) == len(by_rosbags["/r0/odom"]) > 10
        for m in by_rosbags["/r0/odom"]:
            assert m.header.frame_id == "map" and m.child_frame_id == "base_link"
            assert round(m.pose.pose.position.x, 6) in xs  # what was sent, nothing else
            assert m.twist.twist.linear.x == pytest.approx(0.05)
        assert by_rosbags["/tf"][0].transforms[0].child_frame_id == "base_link"
        plan = by_rosbags["/r0/plan"][-1]
        assert len(plan.poses) == 3 and plan.poses[1].pose.position.y == pytest.approx(0.5)
    assert any("/r0/diagnostics" in read_mcap(b / f"{b.name}.mcap") for b in bags)
    # the plan's decision in the safety filter's diagnostics (issue 32 item 4), read back by rosbags
    filt = [views.diagnostic_values(st) for b in bags for d in read_rosbag2(b).get("/r0/diagnostics", [])
            for st in d.status if st.name.endswith("/safety_filter")]
    assert any(v.get("plan_kind") == "look_then_pass" and v.get("look_hold") == "True"
               and "open after 3 views" in v.get("plan_decision", "") and v.get("viewpoint") == "[1.0, 1.0, 0.6]"
               for v in filt), filt[-1:]
    assert sorted(out.parent.glob("run.part*.rrd"))  # the .rrd segments go on beside the bags


def test_bad_bodies_change_nothing_and_the_budget_holds(tmp_path: Path) -> None:
    """Malformed wire bodies are counted and skipped (no message, no exception); with a byte budget the
    oldest closed bags go, the open one stays; a restarted recorder numbers its bags after the last."""
    from services.recorder.mcap_bags import McapRecording

    out = tmp_path / "run.rrd"
    m = McapRecording(out, "r0", 0.0, max_bytes=0, max_age_s=0.0, cloud_budget=100)
    for body in ({"model": "double_integrator", "x": [np.nan] * 6, "position": [0, 0, 0]},
                 {"model": "double_integrator", "x": [0.0] * 6, "position": [0, 0]},
                 {"model": "double_integrator", "x": "abc", "position": [0, 0, 0]},
                 {"model": "double_integrator", "x": [0.0, 1.0], "position": [0, 0, 0]}):
        m.handle("sim.state", body)
    m.handle("plan.path", {"ok": True, "points": [[1, 2]]})
    m.handle("plan.path", {"ok": True, "points": [[np.inf, 0, 0], [0, 0, 0]]})
    assert m.topics is not None and m.topics.rejected == 6
    assert sum(m.bags.written.values()) == 0 and m.bags.errors == 0
    m.handle("sim.state", {"model": "double_integrator", "x": [0.0] * 6, "position": [0, 0, 0], "t_wall": 1e9})
    assert m.bags.written["odom"] == 1
    first = m.close()
    assert first is not None and first.name == "run.bag0001"
    sizes = []
    again = McapRecording(out, "r0", 0.0, max_bytes=1, max_age_s=0.0)  # every closed bag is over budget
    assert again.bags.k == 1 and not first.exists()  # pruned at start, numbering goes on
    for k in range(3):
        again.handle("sim.state", {"model": "double_integrator", "x": [0.0] * 6, "position": [k, 0, 0]})
        sizes.append(again.close())
        again.bags.prune()
    assert [p.name for p in sizes] == ["run.bag0002", "run.bag0003", "run.bag0004"]
    assert not any(p.exists() for p in sizes)  # a 1-byte budget keeps no closed bag


def test_record_lists_the_bags(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                               monkeypatch: pytest.MonkeyPatch) -> None:
    """`splatpilot record` lists the MCAP bags beside the .rrd, closed or not."""
    import json

    from services.cli.recording import cmd_record

    monkeypatch.chdir(tmp_path)
    log_dir = tmp_path / "up"
    (log_dir / "run.bag0001").mkdir(parents=True)
    (log_dir / "run.bag0001" / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    (log_dir / "run.bag0002").mkdir()
    (log_dir / "run.rrd").write_bytes(b"x" * 10)
    state = tmp_path / "up.json"
    state.write_text(json.dumps({"supervisor_pid": os.getpid(), "log_dir": str(log_dir)}))
    assert cmd_record(str(state)) == 0
    out = capsys.readouterr().out
    assert f"{log_dir / 'run.bag0001'}/  MCAP bag\n" in out, out
    assert f"{log_dir / 'run.bag0002'}/  MCAP bag  (open, or cut short" in out and "ros2 bag play" in out, out
