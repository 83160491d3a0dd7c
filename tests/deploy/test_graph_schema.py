"""The graph file's typed model (deploy/schema.py): deploy/graph.toml validates against it, the
JSON schema that `python -m deploy.graph schema` prints is the one generated from it, and the
loader (deploy/graph.py) accepts exactly the fields it names. No processes."""

from __future__ import annotations

import errno
import json
import tomllib
from pathlib import Path

import pytest
from pydantic import ValidationError

from deploy import graph as graph_cli
from deploy.graph import GraphError, load_graph
from deploy.schema import DEFAULT_FIELDS, SECTIONS, SERVICE_FIELDS, STALL_FIELDS, GraphFile, json_schema
from deploy.supervisor import Supervisor
from tests.helpers_proc import ROOT

GRAPH = ROOT / "deploy" / "graph.toml"


def test_deploy_graph_toml_validates_against_the_model() -> None:
    data = tomllib.loads(GRAPH.read_text())
    model = GraphFile.model_validate(data)
    assert [s.name for s in model.service][:2] == ["gateway", "safety"]
    assert model.zenoh.auth == "acl" and "simulator" in model.zenoh.peers
    sim = next(s for s in model.service if s.name == "simulator")
    assert sim.stall is not None and sim.stall.output == "sim/state"


def test_schema_command_prints_the_models_schema(capsys: pytest.CaptureFixture[str]) -> None:
    assert graph_cli.main(["schema"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed == GraphFile.model_json_schema() == json_schema()
    assert set(printed["properties"]) == set(SECTIONS) == {"graph", "zenoh", "vars", "defaults", "service", "fleet",
                                                           "host"}
    service = printed["$defs"]["ServiceEntry"]
    assert set(service["properties"]) == SERVICE_FIELDS and service["additionalProperties"] is False


def test_check_command_loads_the_graph(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert graph_cli.main(["check", str(GRAPH), "--log-dir", str(tmp_path), "--set", "loop=fused"]) == 0
    assert "fused" in capsys.readouterr().out
    assert graph_cli.main(["check", str(GRAPH), "--log-dir", str(tmp_path), "--set", "colour=red"]) == 2


def test_loader_and_model_name_the_same_fields(tmp_path: Path) -> None:
    assert DEFAULT_FIELDS == ("restart", "max_restarts", "backoff", "alive_timeout_s", "env")
    assert STALL_FIELDS == ("input", "output", "after_s", "startup_s")
    head = '[zenoh]\nauth = "off"\n[[service]]\nname = "a"\nmodule = "tests.fake_service"\n'
    for extra in ("colour = 1\n", "stall = { after_s = 1.0, colur = 2 }\n"):
        path = tmp_path / "g.toml"
        path.write_text(head + extra)
        with pytest.raises(GraphError, match="unknown field"):
            load_graph(path, tmp_path)
        with pytest.raises(ValidationError):
            GraphFile.model_validate(tomllib.loads(path.read_text()))
    every = "".join(f"{f} = []\n" for f in ("pubs", "subs", "queryables", "gets")) + (
        'args = ["x"]\nenv = { A = "1" }\nrestart = "on-failure"\nmax_restarts = 2\nalive_timeout_s = 3\n'
        'backoff = { initial_s = 0.1, max_s = 1.0 }\ndoc = "d"\nnice = 1\nrt_priority = 0\nspare = true\n'
        'stall = { after_s = 1.0 }\n')
    path = tmp_path / "g.toml"
    path.write_text(head + every)
    assert [s.name for s in load_graph(path, tmp_path).services] == ["router", "a"]
    GraphFile.model_validate(tomllib.loads(path.read_text()))


def test_state_file_on_a_full_disk_degrades_and_leaves_the_last_one(tmp_path: Path,
                                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """supervisor.state.json goes through shared.osutil.atomic_write: on ENOSPC the supervisor does not
    raise (issue 33: a full disk never stops the graph); it is degraded, writes no more states, the
    last whole state stays and no temporary file is left behind."""
    import shared.osutil

    sup = Supervisor(load_graph(GRAPH, tmp_path), tmp_path)
    sup._write_state()
    before = (tmp_path / "supervisor.state.json").read_text()

    def full(fd: int) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(shared.osutil.os, "fsync", full)
    sup.children["gateway"].state = "alive"
    sup._write_state()
    assert sup.disk.reason is not None and "No space left" in sup.disk.reason
    monkeypatch.undo()
    sup._write_state()  # no more writes once degraded
    assert (tmp_path / "supervisor.state.json").read_text() == before
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")) == []


def test_a_fleet_graph_is_a_graph_file_with_hosts(tmp_path: Path) -> None:
    """deploy.fleet's graph validates against the model and loads; with [[host]] entries every service
    names its host and role, a host's link names a host before it, and peers are refused."""
    from deploy.fleet import generate, to_toml

    path = tmp_path / "fleet.toml"
    path.write_text(to_toml(generate(2, 2)))
    GraphFile.model_validate(tomllib.loads(path.read_text()))
    g = load_graph(path, tmp_path)
    assert [h.name for h in g.hosts] == ["h0", "h1"] and g.fleet["robots"] == ["r0", "r1"]
    text = path.read_text()
    for bad, match in ((text.replace('host = "h1"', 'host = "h7"', 1), "host"),
                       (text.replace('link = "h0"', 'link = "h5"'), "link"),
                       (text.replace('[zenoh]\n', '[zenoh]\npeers = ["gateway"]\n'), "peers")):
        path.write_text(bad)
        with pytest.raises(GraphError, match=match):
            load_graph(path, tmp_path)
