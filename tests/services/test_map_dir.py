"""One copy of each map version per host: the map store writes every version into the map dir,
fetch_map maps that file (the same inode in every process), a version switch maps the new file,
old versions are removed, and a host without a store writes the file from the chunks it fetched."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from shared.maps.digest import map_digest
from shared.maps.mapfile import list_versions
from shared.maps.scenes import make_scene
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.mapwire import fetch_map
from shared.wire.node import ServiceNode
from tests.helpers_proc import python_module, router, start_process, wait_until

KEYS = Keys("r0", prefix="mapdir")
ROOT = Path(__file__).resolve().parents[2]


def _mapped_files(pid: int | str, directory: Path) -> set[tuple[str, int]]:
    """(file name, inode) of every file of `directory` that process `pid` maps."""
    out = set()
    for line in Path(f"/proc/{pid}/maps").read_text().splitlines():
        parts = line.split(maxsplit=5)
        if len(parts) == 6 and parts[5].startswith(str(directory)):
            out.add((Path(parts[5]).name, int(parts[4])))
    return out


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    d = tmp_path_factory.mktemp("mapdir")
    maps = d / "maps"
    with router(d / "router") as endpoint:
        proc = start_process(python_module("services.map_store", "--connect", endpoint, "--scene", "tiny",
                                           "--prefix", "mapdir", "--map-dir", str(maps), "--keep-versions", "2"),
                             d / "map_store.log")
        with proc, ServiceNode("tester", KEYS, zenoh_config(connect=[endpoint])) as node:
            wait_until(lambda: "map_store" in node.alive_services(timeout=0.5), 30, "map_store liveliness")
            yield node, proc, maps, endpoint
            assert proc.stop(signal.SIGINT) == 0, proc.log()


def test_services_on_one_host_map_the_same_file(setup, tmp_path: Path) -> None:
    node, proc, maps, endpoint = setup
    version, m = fetch_map(node, KEYS, map_dir=maps)
    assert m.equals(make_scene("tiny").map) and not m.means.flags.writeable
    mine = _mapped_files("self", maps)
    assert any(name.startswith("base-") for name, _ in mine), mine  # (tiny has no pos_var column)
    assert mine <= _mapped_files(proc.popen.pid, maps)  # the store serves from the same file
    # a second service process on this host: the same inodes
    script = ("import sys, time, pathlib\n"
              "from shared.wire.config import zenoh_config\nfrom shared.wire.keys import Keys\n"
              "from shared.wire.mapwire import fetch_map\nfrom shared.wire.node import ServiceNode\n"
              f"with ServiceNode('other', Keys('r0', prefix='mapdir'), zenoh_config(connect=[{endpoint!r}])) as n:\n"
              f"    v, m = fetch_map(n, n.keys, map_dir={str(maps)!r})\n"
              "    print(v, flush=True)\n    sys.stdin.readline()\n")
    other = subprocess.Popen([sys.executable, "-c", script], cwd=ROOT, stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        assert other.stdout is not None and other.stdin is not None
        assert int(other.stdout.readline()) == version
        assert _mapped_files(other.pid, maps) == mine
        other.stdin.write("\n")
        other.stdin.flush()
        assert other.wait(10) == 0
    finally:
        if other.poll() is None:
            other.kill()


def test_version_switch_maps_the_new_file_and_old_ones_go(setup) -> None:
    node, proc, maps, _ = setup
    version, m = fetch_map(node, KEYS, map_dir=maps)
    for i in range(3):
        (r,) = node.get(KEYS.map_update, "map.update", {"op": "pos_var", "base_version": version,
                                                        "indices": [i], "pos_var": [0.5 + i]}, timeout=5)
        assert r["ok"] is True, r
        t0 = time.perf_counter()
        new_version, m2 = fetch_map(node, KEYS, map_dir=maps)
        assert time.perf_counter() - t0 < 2.0
        assert new_version == version + 1 and m2.pos_var is not None and m2.pos_var[i] == np.float32(0.5 + i)
        assert map_digest(m2) == r["digest"]
        assert not m2.pos_var.flags.writeable
        assert any(n.startswith(f"map-v{new_version:010d}") for n, _ in _mapped_files("self", maps))
        assert any(n.startswith(f"map-v{new_version:010d}") for n, _ in _mapped_files(proc.popen.pid, maps))
        version = new_version
    assert [v for v, _ in list_versions(maps)] == [version - 1, version]  # --keep-versions 2
    assert len(list(maps.glob("base-*.spm"))) == 1
    del m, m2


def test_a_host_without_the_file_fetches_chunks_and_writes_it(setup, tmp_path: Path) -> None:
    node, _, maps, _ = setup
    other_host = tmp_path / "other-host-maps"
    version, m = fetch_map(node, KEYS, map_dir=other_host, chunk_size=500)
    assert [v for v, _ in list_versions(other_host)] == [version]
    names = {n for n, _ in _mapped_files("self", other_host)}
    assert any(n.startswith("base-") for n in names)  # the fetched copy was replaced by the mapped file
    v2, m2 = fetch_map(node, KEYS, map_dir=other_host)
    assert v2 == version and m2.equals(m)
    _, m3 = fetch_map(node, KEYS, map_dir=False)  # no map dir: chunks, in memory
    assert m3.equals(m)


def test_simulator_ground_truth_maps_the_map_stores_base(setup, monkeypatch) -> None:
    from services.simulator.service import _share_with_host
    from shared.maps.source import MapSource, load_map

    node, proc, maps, _ = setup
    own = load_map(MapSource(scene="tiny"))  # what the simulator loads (a private copy)
    monkeypatch.setenv("SPLATPILOT_MAP_DIR", str(maps))
    gt = _share_with_host(own)
    assert gt is not None and gt.equals(own)
    store_bases = {f for f in _mapped_files(proc.popen.pid, maps) if f[0].startswith("base-")}
    mine = {f for f in _mapped_files("self", maps) if f[0].startswith("base-")}
    assert store_bases and store_bases <= mine  # the same file, the same inode: shared pages
    assert len(list(maps.glob("base-*.spm"))) == 1  # nothing written beside it
    monkeypatch.setenv("SPLATPILOT_MAP_DIR", "off")
    assert _share_with_host(own) is own
