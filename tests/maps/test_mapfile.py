"""shared.maps.mapfile and shared.maps.mapformat: versioned, memory-mapped map files (round trip,
torn / garbled / digest)."""

from __future__ import annotations

import mmap
import os
import time
from pathlib import Path

import numpy as np
import pytest

from shared.maps.digest import base_digest, map_digest
from shared.maps.mapfile import (
    base_path,
    list_versions,
    open_mapfile,
    prune_mapdir,
    shared_base,
    write_mapfile,
)
from shared.maps.mapformat import MapFileError, read_header
from shared.maps.splatmap import SplatMap


def _map(n: int = 500, seed: int = 0, sh_rest: bool = True, pos_var: bool = True) -> SplatMap:
    rng = np.random.default_rng(seed)
    return SplatMap(means=rng.normal(size=(n, 3)), quats=rng.normal(size=(n, 4)) + [2, 0, 0, 0],
                    log_scales=rng.normal(-3, 0.3, (n, 3)), opacity_logits=rng.normal(size=n),
                    sh_dc=rng.normal(size=(n, 3)), sh_rest=rng.normal(size=(n, 45)) if sh_rest else None,
                    pos_var=rng.uniform(0, 0.01, n) if pos_var else None,
                    extra={"f_custom": rng.normal(size=n).astype(np.float32)})


def _replace(path: Path, data: bytes) -> None:
    tmp = path.with_suffix(".new")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _is_mapped(a: np.ndarray) -> bool:
    b: object = a
    while b is not None:
        if isinstance(b, mmap.mmap):
            return True
        b = getattr(b, "base", None)
    return False


@pytest.mark.parametrize("sh_rest,pos_var", [(True, True), (False, False)])
def test_round_trip_is_bitwise_and_memory_mapped(tmp_path: Path, sh_rest: bool, pos_var: bool) -> None:
    m = _map(sh_rest=sh_rest, pos_var=pos_var)
    path = write_mapfile(m, tmp_path, 7)
    version, got = open_mapfile(path)
    assert version == 7 and got.equals(m)
    assert map_digest(got) == map_digest(m) and path.name.startswith("map-v0000000007-")
    for a in (got.means, got.quats, got.sh_dc):
        assert not a.flags.writeable and _is_mapped(a)
        with pytest.raises(ValueError):
            a[0] = 0
    assert not os.access(path, os.W_OK) or os.geteuid() == 0  # files are read-only


def test_versions_share_one_base(tmp_path: Path) -> None:
    m = _map()
    write_mapfile(m, tmp_path, 1)
    m2 = m.with_pos_var(np.full(len(m), 0.5, np.float32))
    p2 = write_mapfile(m2, tmp_path, 2)
    assert len(list(tmp_path.glob("base-*.spm"))) == 1
    assert [v for v, _ in list_versions(tmp_path)] == [1, 2]
    assert open_mapfile(p2)[1].equals(m2)


def test_empty_map(tmp_path: Path) -> None:
    m = _map(n=0, sh_rest=False)
    assert open_mapfile(write_mapfile(m, tmp_path, 1))[1].equals(m)


def test_torn_file_is_refused(tmp_path: Path) -> None:
    m = _map()
    p = write_mapfile(m, tmp_path, 1)
    b = base_path(tmp_path, base_digest(m.with_pos_var(None)))
    data = b.read_bytes()
    os.chmod(b, 0o644)
    b.write_bytes(data[: len(data) // 2])
    with pytest.raises(MapFileError, match="torn map file"):
        open_mapfile(p)


def test_garbled_file_is_refused(tmp_path: Path) -> None:
    p = write_mapfile(_map(), tmp_path, 1)
    os.chmod(p, 0o644)
    p.write_bytes(b"not a map file at all" * 10)
    with pytest.raises(MapFileError, match="bad magic"):
        open_mapfile(p)
    q = tmp_path / "map-v0000000009-0000000000000000.spm"
    q.write_bytes(b"SPLATPILOT-MAP1\n" + (50).to_bytes(8, "little") + b"{garbage")
    with pytest.raises(MapFileError, match="garbled header|torn"):
        open_mapfile(q)
    with pytest.raises(MapFileError, match="no such map file"):
        open_mapfile(tmp_path / "missing.spm")


def test_digest_mismatch_is_refused(tmp_path: Path) -> None:
    m = _map()
    p = write_mapfile(m, tmp_path, 1)
    b = base_path(tmp_path, base_digest(m.with_pos_var(None)))
    data = bytearray(b.read_bytes())
    means = next(c for c in read_header(b)["columns"] if c["name"] == "means")
    data[means["offset"] + 5] ^= 0x01  # one byte of a column, same size
    _replace(b, bytes(data))  # a new inode: checked again
    with pytest.raises(MapFileError, match="content digest"):
        open_mapfile(p)
    # the version file's own column (pos_var) is checked against the version digest
    p2 = write_mapfile(m.with_pos_var(np.full(len(m), 0.25, np.float32)), tmp_path / "other", 3)
    data = bytearray(p2.read_bytes())
    pv = next(c for c in read_header(p2)["columns"] if c["name"] == "pos_var")
    data[pv["offset"] + 2] ^= 0x01
    _replace(p2, bytes(data))
    with pytest.raises(MapFileError, match="content digest"):
        open_mapfile(p2)


def test_prune_keeps_the_newest_and_their_base(tmp_path: Path) -> None:
    m = _map()
    for v in range(1, 6):
        write_mapfile(m.with_pos_var(np.full(len(m), v, np.float32)), tmp_path, v)
    other = _map(seed=1)
    write_mapfile(other, tmp_path / "x", 1)
    ob = next((tmp_path / "x").glob("base-*.spm"))
    os.replace(ob, tmp_path / ob.name)  # an unused base
    os.utime(tmp_path / ob.name, (0, 0))
    _, mapped = open_mapfile(list_versions(tmp_path)[0][1])
    removed = prune_mapdir(tmp_path, keep=2)
    assert [v for v, _ in list_versions(tmp_path)] == [4, 5]
    assert tmp_path / ob.name in removed and len(list(tmp_path.glob("base-*.spm"))) == 1
    assert mapped.equals(m.with_pos_var(np.full(len(m), 1, np.float32)))  # still mapped after unlink


def _inodes_mapped(paths: list[Path]) -> set[int]:
    """Inodes of the given files that this process maps (/proc/self/maps)."""
    want = {os.stat(p).st_ino for p in paths}
    got = set()
    for line in Path("/proc/self/maps").read_text().splitlines():
        parts = line.split()
        if len(parts) >= 6 and int(parts[4]) in want:
            got.add(int(parts[4]))
    return got


def test_shared_base_maps_the_map_stores_file(tmp_path: Path) -> None:
    m = _map(300, seed=4)
    vpath = write_mapfile(m, tmp_path, 1)  # what the map store writes
    bpath = base_path(tmp_path, base_digest(m))
    ino = os.stat(bpath).st_ino
    own = SplatMap(means=np.array(m.means), quats=np.array(m.quats), log_scales=np.array(m.log_scales),
                   opacity_logits=np.array(m.opacity_logits), sh_dc=np.array(m.sh_dc), sh_rest=np.array(m.sh_rest),
                   extra={k: np.array(v) for k, v in m.extra.items()})  # a private copy (the simulator's)
    shared = shared_base(own, tmp_path)
    assert shared.equals(own) and _is_mapped(shared.means) and _is_mapped(shared.sh_rest)
    assert os.stat(bpath).st_ino == ino  # not rewritten
    assert ino in _inodes_mapped([bpath]) and vpath.is_file()
    # absent: written, then mapped; a second caller maps the same file
    other = tmp_path / "other"
    a = shared_base(own, other)
    b = shared_base(own, other)
    assert a.equals(own) and b.equals(own)
    assert len(list(other.glob("base-*.spm"))) == 1 and not list(other.glob("map-v*"))
    keep = own.with_pos_var(np.full(len(own), 0.25, np.float32))
    assert shared_base(keep, other).pos_var is not None


def test_versions_opened_by_one_process_share_its_open_base(tmp_path: Path) -> None:
    m = _map(200, seed=6)
    p1 = write_mapfile(m, tmp_path, 1)
    p2 = write_mapfile(m.with_pos_var(np.full(len(m), 0.5, np.float32)), tmp_path, 2)
    _, a = open_mapfile(p1)
    _, b = open_mapfile(p2)
    assert b.means is a.means and b.sh_rest is a.sh_rest  # one open base: not mapped or validated again
    assert b.pos_var is not None and a.pos_var is not None and b.pos_var[0] == np.float32(0.5)
    others = [_map(50, seed=s) for s in (7, 8)]
    for k, o in enumerate(others):
        open_mapfile(write_mapfile(o, tmp_path, 3 + k))
    _, c = open_mapfile(p2)  # two other bases opened since: this one is opened again
    assert c.means is not a.means and c.equals(m.with_pos_var(np.full(len(m), 0.5, np.float32)))


def _resident_kb(path: Path) -> int:
    """This process's resident kB of its mappings of `path` (/proc/self/smaps)."""
    total, inside = 0, False
    for line in Path("/proc/self/smaps").read_text().splitlines():
        head = line.split()
        if head and "-" in head[0] and len(head) >= 5 and all(c in "0123456789abcdef-" for c in head[0]):
            inside = len(head) >= 6 and head[-1] == str(path)
        elif inside and line.startswith("Rss:"):
            total += int(head[1])
    return total


def test_digest_check_leaves_only_what_is_read_resident(tmp_path: Path) -> None:
    """The digest check reads every page of a base; afterwards the process holds none of them
    resident (they stay in the page cache), and a column it reads comes back alone: the SH
    coefficients that only the map store serves do not count in every process's memory."""
    m = _map(n=40000, seed=7)
    p = write_mapfile(m, tmp_path, 1)
    b = base_path(tmp_path, base_digest(m.with_pos_var(None)))
    _, got = open_mapfile(p)
    size_kb = b.stat().st_size // 1024
    assert size_kb > 8000
    assert _resident_kb(b) < 0.05 * size_kb  # the check read it all; none of it stays resident here
    np.testing.assert_array_equal(np.asarray(got.means), m.means)  # reading a column faults it back in
    means_kb = m.means.nbytes // 1024
    assert 0.5 * means_kb <= _resident_kb(b) < 0.05 * size_kb + 2 * means_kb
    assert got.equals(m)  # the content is unchanged by the advice


def _new_process(monkeypatch) -> list[int]:
    """Forget this process's checks and open bases (as another process of the host), and count
    the content digests computed from now on."""
    import shared.maps.mapfile as mf

    monkeypatch.setattr(mf, "_verified", set())
    monkeypatch.setattr(mf, "_bases", {})
    calls: list[int] = []
    real = mf._base_digest  # shared.maps.digest.base_digest, as the map files use it

    def counting(m: SplatMap) -> str:
        calls.append(len(m))
        return real(m)

    monkeypatch.setattr(mf, "_base_digest", counting)
    return calls


def test_a_base_is_checked_once_per_host_and_again_when_changed(tmp_path: Path, monkeypatch) -> None:
    m = _map(n=3000, seed=9)
    p = write_mapfile(m, tmp_path, 1)
    b = base_path(tmp_path, base_digest(m.with_pos_var(None)))
    assert (tmp_path / (b.name + ".verified")).is_file()  # the writer recorded what it wrote
    calls = _new_process(monkeypatch)
    _, got = open_mapfile(p)
    assert got.equals(m) and calls == []  # another process trusts the host's record
    # the file changed in place (same inode): its mtime moved, so it is checked again, and refused
    time.sleep(0.05)  # past the file system's timestamp tick
    os.chmod(b, 0o644)
    means = next(c for c in read_header(b)["columns"] if c["name"] == "means")
    with open(b, "r+b") as f:
        f.seek(means["offset"] + 3)
        byte = f.read(1)
        f.seek(means["offset"] + 3)
        f.write(bytes([byte[0] ^ 0x10]))
    calls = _new_process(monkeypatch)
    with pytest.raises(MapFileError, match="content digest"):
        open_mapfile(p)
    assert calls == [len(m)]
    # no record (a base copied in by hand): checked, then recorded for the next process
    (tmp_path / (b.name + ".verified")).unlink()
    p2 = write_mapfile(m, tmp_path / "other", 1)
    b2 = base_path(tmp_path / "other", base_digest(m.with_pos_var(None)))
    (tmp_path / "other" / (b2.name + ".verified")).unlink()
    calls = _new_process(monkeypatch)
    open_mapfile(p2)
    assert calls == [len(m)] and (tmp_path / "other" / (b2.name + ".verified")).is_file()
    calls = _new_process(monkeypatch)
    open_mapfile(p2)
    assert calls == []


def test_a_derived_file_is_checked_once_per_host(tmp_path: Path, monkeypatch) -> None:
    import shared.maps.mapfile as mf

    path = mf.derived_path(tmp_path, "a" * 64, "thing")
    arrays = {"x": np.arange(5000, dtype=np.float64), "y": np.ones((10, 3), np.int64)}
    mf.write_derived(path, "a" * 64, {"k": 1}, arrays)
    real = mf._arrays_digest
    calls: list[int] = []
    monkeypatch.setattr(mf, "_arrays_digest", lambda a, m: calls.append(1) or real(a, m))
    meta, got = mf.open_derived(path, "a" * 64)  # the writer's record: trusted
    assert meta == {"k": 1} and calls == [] and np.array_equal(got["x"], arrays["x"])
    time.sleep(0.05)  # past the file system's timestamp tick (the record's limit: docs of mapfile)
    os.chmod(path, 0o644)
    raw = bytearray(path.read_bytes())
    x = next(c for c in read_header(path)["columns"] if c["name"] == "x")
    raw[x["offset"] + 9] ^= 0x01  # in place: the record no longer matches, the digest is checked and differs
    with open(path, "r+b") as f:
        f.write(bytes(raw))
    with pytest.raises(MapFileError, match="content digest"):
        mf.open_derived(path, "a" * 64)
    assert calls == [1]
