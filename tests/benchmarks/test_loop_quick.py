"""The loop and ping-pong benchmarks run end to end (short versions; figures come from the
full runs, docs/design/loop.md). benchmarks.loop once broke silently when the bus got its ACL: this
keeps it working in every topology it offers."""

from __future__ import annotations

from pathlib import Path

import pytest

from benchmarks import loop, pingpong


@pytest.mark.slow
@pytest.mark.parametrize("topology", ["fused", "peer"])
def test_loop_benchmark_row(tmp_path: Path, topology: str) -> None:
    row = loop.run_rate(100.0, 3.0, "stonehenge", tmp_path / topology, warmup_s=0.5, topology=topology)
    assert row["topology"] == topology and row["n_splats"] and row["n_splats"] > 90_000
    assert row["ticks"] >= 200 and not row["collided"]
    # nearly every state answered by a command, latency measured by the simulator itself
    assert row["commands_answering"] >= 0.8 * row["states_published"], row
    assert row["latency_ms_p50"] is not None and 0.0 < row["latency_ms_p50"] <= row["latency_ms_p99"]
    assert row["cmd_status"].get("ok", 0) > 0, row["cmd_status"]
    # the loop's own hops (20 Hz telemetry copies, the simulator's histogram): parts of the latency
    assert row["state_hop_samples"] >= 20, row
    assert 0.0 < row["state_hop_ms_p50"] < row["latency_ms_p50"], row
    assert 0.0 < row["cmd_hop_ms_p50"] < row["latency_ms_p50"], row
    assert row["handoff_ms_p50"] is not None and row["handoff_ms_p50"] >= 0.0, row
    # the tick's own part (wake -> command put) lies inside the latency
    assert row["tick_ms_p50"] is not None and 0.0 < row["tick_ms_p50"] < row["latency_ms_p50"], row


def test_pingpong_peers_link_directly(tmp_path: Path) -> None:
    out = tmp_path / "pingpong.json"
    assert pingpong.main(["--n", "60", "--rate-hz", "200", "--topologies", "client,peer", "--out", str(out)]) == 0
    import json

    rows = {r["topology"]: r for r in json.loads(out.read_text())["rows"]}
    assert rows["client"]["direct_peers"] == 0 and rows["peer"]["direct_peers"] == 1
    assert all(r["lost"] == 0 and r["rtt_ms_p50"] > 0 for r in rows.values())
