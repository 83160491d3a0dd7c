"""Map files: one immutable, memory-mappable copy of each map version per host.

A map directory holds two kinds of file, both in the layout of shared.maps.mapformat:

    base-<base_digest[:32]>.spm           every stored array but pos_var (means, quats,
                                          log_scales, opacity_logits, sh_dc, sh_rest?, extra.*)
    map-v<version:010d>-<digest[:16]>.spm  one map version: its pos_var (if any) and the name
                                          and digest of its base file

Versions of a map differ only in the belief variance (the map store changes nothing else),
so a version costs 4 bytes a splat and the large base is written once for all of them.

(and derived files: arrays computed from a base, e.g. the barrier's spatial index).

`open_mapfile(path)` checks the magic, header and file size (a torn or garbled file raises
MapFileError), maps every column read-only (np.memmap, mode "r": the operating system shares
the pages between every process that maps the file), and checks the content digest
(shared.maps.digest.base_digest / map_digest, the ones the map store reports) before it
returns the SplatMap. The digest of a base file is checked once per host: the process that
writes a base, or first checks it, records the file's inode, size, mtime and ctime beside it
(`base-....spm.verified`); a process that finds the record matching trusts it (a write or a chmod
changes them; files are read-only), and one without it reads the whole file. (A change within
the file system's timestamp tick after the record, a few ms, would go unseen.) A later open in
the same process (a version switch) trusts its own check. After a check the
process drops the pages the check read from its mapping (`release_pages`, MADV_DONTNEED: they
stay in the page cache), so each process's resident set holds the columns it reads, not the
whole file (the SH coefficients, most of a base file, are read by the map store alone).

`write_mapfile(map, dir, version)` writes the base (unless present) and the version file,
each to a temporary name, fsynced, then renamed into place: a reader sees the whole file or
none. Files are made read-only. `prune_mapdir(dir, keep)` removes all but the newest `keep`
version files and the bases no remaining file names (a process that still maps a removed file
keeps its pages until it drops the map: POSIX unlink semantics).
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import logging
import os
import re
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from shared.maps.digest import base_digest as _base_digest
from shared.maps.digest import hash_array, map_digest
from shared.maps.mapformat import FORMAT, MapFileError, map_columns, read_header, release_pages, write_file
from shared.maps.splatmap import SplatMap
from shared.osutil import atomic_write

__all__ = ["MAP_DIR_ENV", "default_map_dir", "version_path", "find_version", "write_mapfile",
           "open_mapfile", "prune_mapdir", "list_versions", "shared_base", "derived_path",
           "write_derived", "open_derived", "file_lock", "mapped_base_digest", "mapped_base_file"]

log = logging.getLogger("splatpilot.mapfile")

MAP_DIR_ENV = "SPLATPILOT_MAP_DIR"
_VERSION_RE = re.compile(r"^map-v(\d{10})-([0-9a-f]{16})\.spm$")
_BASE_COLUMNS = ("means", "quats", "log_scales", "opacity_logits", "sh_dc", "sh_rest")

_verified_lock = threading.Lock()
_verified: set[tuple[str, int, int, int, str]] = set()  # (path, inode, size, mtime_ns, digest) checked here


def default_map_dir() -> Path | None:
    """The host's map directory for a service: $SPLATPILOT_MAP_DIR ("off": none), else
    $SPLATPILOT_LOG_DIR/maps (set by the supervisor), else None (no map files)."""
    d = os.environ.get(MAP_DIR_ENV, "").strip()
    if d.lower() == "off":
        return None
    if d:
        return Path(d)
    log_dir = os.environ.get("SPLATPILOT_LOG_DIR", "").strip()
    return Path(log_dir) / "maps" if log_dir else None


def version_path(directory: str | os.PathLike[str], version: int, digest: str) -> Path:
    return Path(directory) / f"map-v{int(version):010d}-{digest[:16]}.spm"


def base_path(directory: str | os.PathLike[str], base_digest: str) -> Path:
    return Path(directory) / f"base-{base_digest[:32]}.spm"


def find_version(directory: str | os.PathLike[str], version: int, digest: str) -> Path | None:
    p = version_path(directory, version, digest)
    return p if p.is_file() else None


def list_versions(directory: str | os.PathLike[str]) -> list[tuple[int, Path]]:
    """(version, path) of every version file in `directory`, oldest first."""
    try:
        names = os.listdir(directory)
    except OSError:
        return []
    out = [(int(m.group(1)), Path(directory) / n) for n in names if (m := _VERSION_RE.match(n))]
    return sorted(out)


# ---------------------------------------------------------------------------- writing


def _columns(m: SplatMap, kind: str) -> list[tuple[str, np.ndarray]]:
    if kind == "version":
        return [] if m.pos_var is None else [("pos_var", np.ascontiguousarray(m.pos_var))]
    cols = [(name, np.ascontiguousarray(getattr(m, name))) for name in _BASE_COLUMNS if getattr(m, name) is not None]
    cols += [(f"extra.{k}", np.ascontiguousarray(np.asarray(m.extra[k]))) for k in sorted(m.extra)]
    return cols


def write_mapfile(m: SplatMap, directory: str | os.PathLike[str], version: int, *,
                  base_digest: str | None = None, digest: str | None = None) -> Path:
    """Write version `version` of `m` into `directory` (its base too, unless there): the
    version file's path. `base_digest` / `digest` (shared.maps.digest) if already known."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    bdig = base_digest if base_digest is not None else _base_digest(m)
    dig = digest if digest is not None else map_digest(m, bdig)
    bpath = _ensure_base(m, d, bdig)
    vpath = version_path(d, version, dig)
    if not vpath.is_file():
        write_file(vpath, {"format": FORMAT, "kind": "version", "n": len(m), "version": int(version),
                           "digest": dig, "base_digest": bdig, "base_file": bpath.name},
                   _columns(m, "version"))
    return vpath


@contextlib.contextmanager
def _dir_lock(d: Path) -> Iterator[None]:
    """An exclusive lock on the map directory (its .lock file) while a base is checked and
    written: two processes writing the same base at once would leave two inodes, and the one
    that mapped the first would keep a second copy of the map."""
    with open(d / ".lock", "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _ensure_base(m: SplatMap, d: Path, bdig: str) -> Path:
    bpath = base_path(d, bdig)
    with _dir_lock(d):
        if not _base_ok(bpath, bdig, len(m)):
            write_file(bpath, {"format": FORMAT, "kind": "base", "n": len(m), "base_digest": bdig},
                       _columns(m, "base"))
            _mark_verified(bpath, bdig)  # written from a map whose digest is bdig
            _record_host_verified(bpath, bdig)
    return bpath


def shared_base(m: SplatMap, directory: str | os.PathLike[str]) -> SplatMap:
    """`m` with its stored arrays (all but pos_var) replaced by read-only maps of the host's base
    file for them in `directory` (written first if absent): a process holding a map that the
    map store also serves (the simulator's ground truth) shares its pages instead of holding a
    copy. The content digest is checked; pos_var is kept as it is."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    bdig = _base_digest(m)
    bpath = _ensure_base(m, d, bdig)
    return _open_base(bpath, bdig, True).with_pos_var(m.pos_var)


def _base_ok(path: Path, digest: str, n: int) -> bool:
    """A usable base file is already there (its header agrees; the content is checked on open)."""
    try:
        header = read_header(path)
    except (MapFileError, OSError):
        return False
    return bool(header.get("base_digest") == digest and header.get("n") == n)


# ---------------------------------------------------------------------------- reading


def _key(path: Path, digest: str) -> tuple[str, int, int, int, str]:
    st = path.stat()
    return (str(path.resolve()), st.st_ino, st.st_size, st.st_mtime_ns, digest)


def _mark_verified(path: Path, digest: str) -> None:
    with _verified_lock:
        _verified.add(_key(path, digest))


_bases_lock = threading.Lock()
_bases: dict[tuple[str, int, int, int, str], SplatMap] = {}  # the bases this process opened last
_BASES_KEPT = 2  # (read-only file maps: holding one costs address space, not memory of its own)


def _open_base(path: Path, expected: str, verify: bool) -> SplatMap:
    """The base map of `path`; the one this process opened before when it is among the last
    `_BASES_KEPT` (a version switch then neither maps nor validates the base again, and its
    arrays are the same objects: consumers recognise the same geometry at once)."""
    try:
        key = _key(path, expected)
    except OSError as e:
        raise MapFileError(f"{path}: no such map file") from e
    with _bases_lock:
        held = _bases.get(key)
        verified = key in _verified
    if held is not None and (verified or not verify):
        return held
    m = _open_base_file(path, expected, verify)
    with _bases_lock:
        _bases[key] = m
        while len(_bases) > _BASES_KEPT:
            del _bases[next(iter(_bases))]
    return m


def _open_base_file(path: Path, expected: str, verify: bool) -> SplatMap:
    header = read_header(path)
    if header.get("kind") != "base" or header.get("base_digest") != expected:
        raise MapFileError(f"{path}: not the base {expected[:16]}... (header: kind {header.get('kind')!r}, "
                           f"base_digest {str(header.get('base_digest'))[:16]}...)")
    cols = map_columns(path, header)
    missing = [c for c in _BASE_COLUMNS[:5] if c not in cols]
    if missing:
        raise MapFileError(f"{path}: missing column(s) {missing}")
    extra = {k[len("extra."):]: v for k, v in cols.items() if k.startswith("extra.")}
    key = _key(path, expected)
    with _verified_lock:
        known = key in _verified
    if verify and not known and _host_verified(path, expected):
        known = True  # checked on this host since it was written (the file is unchanged: same inode, size, mtime)
        _mark_verified(path, expected)
    try:
        make = SplatMap.from_checked if verify else SplatMap
        # (verify: a file whose content digest is the one expected holds what was written from a
        # valid map, so the values are not scanned again; shapes and dtypes are checked)
        m = make(means=cols["means"], quats=cols["quats"], log_scales=cols["log_scales"],
                 opacity_logits=cols["opacity_logits"], sh_dc=cols["sh_dc"], sh_rest=cols.get("sh_rest"), extra=extra)
    except ValueError as e:
        raise MapFileError(f"{path}: garbled content: {e}") from e
    if verify and not known:
        got = _base_digest(m)
        if got != expected:
            release_pages(_map_arrays(m))
            raise MapFileError(f"{path}: content digest {got[:16]}... differs from {expected[:16]}...; "
                               f"not used")
        _mark_verified(path, expected)
        _record_host_verified(path, expected)
    release_pages(_map_arrays(m))  # the checks read every page: keep resident only what is used after
    return m


def _verified_path(base: Path) -> Path:
    return base.with_name(base.name + ".verified")


def _record_host_verified(path: Path, digest: str) -> None:
    """Record beside the base that its content digest was checked (or it was written from a map
    of that digest), with the file's inode, size and mtime: the other processes of the host then
    trust it while it is unchanged instead of reading 1.4 GB each at 6M splats."""
    try:
        st = path.stat()
        text = json.dumps({"inode": st.st_ino, "size": st.st_size, "mtime_ns": st.st_mtime_ns,
                           "ctime_ns": st.st_ctime_ns, "digest": digest})
        def write(f: BinaryIO) -> None:
            f.write(text.encode())

        atomic_write(_verified_path(path), write, mode=0o444)
    except OSError as e:
        log.debug("mapfile: cannot record the check of %s: %s", path, e)


def _host_verified(path: Path, digest: str) -> bool:
    try:
        rec = json.loads(_verified_path(path).read_text())
        st = path.stat()
    except (OSError, ValueError):
        return False
    return bool(isinstance(rec, dict) and rec.get("digest") == digest and rec.get("inode") == st.st_ino
                and rec.get("size") == st.st_size and rec.get("mtime_ns") == st.st_mtime_ns
                and rec.get("ctime_ns") == st.st_ctime_ns)


def _map_arrays(m: SplatMap) -> list[np.ndarray | None]:
    return [m.means, m.quats, m.log_scales, m.opacity_logits, m.sh_dc, m.sh_rest, m.pos_var, *m.extra.values()]


def open_mapfile(path: str | os.PathLike[str], *, verify: bool = True) -> tuple[int, SplatMap]:
    """(version, map) of a version file, every array a read-only memory map of the files.
    MapFileError if a file is missing, torn or garbled, or (verify) a digest differs."""
    p = Path(path)
    header = read_header(p)
    if header.get("kind") != "version":
        raise MapFileError(f"{p}: not a version file (kind {header.get('kind')!r})")
    try:
        version, digest, bdig = int(header["version"]), str(header["digest"]), str(header["base_digest"])
        bname = str(header["base_file"])
    except (KeyError, TypeError, ValueError) as e:
        raise MapFileError(f"{p}: garbled header ({e})") from e
    if "/" in bname or bname.startswith("."):
        raise MapFileError(f"{p}: garbled base file name {bname!r}")
    base = _open_base(p.parent / bname, bdig, verify)
    cols = map_columns(p, header)
    if header.get("n") != len(base):
        raise MapFileError(f"{p}: {header.get('n')} splats, its base {bname} has {len(base)}")
    try:
        m = base.with_pos_var(cols.get("pos_var"))
    except ValueError as e:
        raise MapFileError(f"{p}: garbled content: {e}") from e
    if verify and map_digest(m, bdig) != digest:
        raise MapFileError(f"{p}: content digest differs from {digest[:16]}...; not used")
    return version, m


# ---------------------------------------------------------------------------- derived files


def derived_path(directory: str | os.PathLike[str], base_digest: str, what: str) -> Path:
    """The file of arrays derived from a base (e.g. the barrier's spatial index): immutable,
    like the base, and removed with it (prune_mapdir)."""
    if not re.fullmatch(r"[a-z0-9_]{1,40}", what):
        raise ValueError(f"what: expected [a-z0-9_]{{1,40}}, got {what!r}")
    return Path(directory) / f"derived-{base_digest[:32]}-{what}.spm"


def _arrays_digest(arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> str:
    h = hashlib.sha256(json.dumps(meta, sort_keys=True).encode())
    for name in sorted(arrays):
        hash_array(h, name, arrays[name])
    return h.hexdigest()


def write_derived(path: Path, base_digest: str, meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
    """Write a derived file (temporary name, fsync, rename); `meta` (JSON) and the arrays'
    content digest go into its header."""
    cols = [(k, np.ascontiguousarray(arrays[k])) for k in sorted(arrays)]
    digest = _arrays_digest(dict(cols), meta)
    write_file(path, {"format": FORMAT, "kind": "derived", "n": 0, "base_digest": base_digest, "meta": meta,
                      "digest": digest}, cols)
    _record_host_verified(path, digest)  # written from these arrays


def open_derived(path: Path, base_digest: str) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """(meta, arrays memory-mapped read-only) of a derived file of base `base_digest`; its
    content digest is checked (once per host, as a base's). MapFileError if missing, torn,
    garbled or of another base."""
    header = read_header(path)
    if header.get("kind") != "derived" or header.get("base_digest") != base_digest:
        raise MapFileError(f"{path}: not derived from base {base_digest[:16]}...")
    arrays = map_columns(path, header, rows=False)
    meta = header.get("meta")
    digest = str(header.get("digest"))
    if isinstance(meta, dict) and _host_verified(path, digest):  # checked on this host since it was written
        return meta, arrays
    ok = isinstance(meta, dict) and _arrays_digest(arrays, meta) == digest
    release_pages(list(arrays.values()))  # the check read every page: keep resident only what is used
    if not ok or not isinstance(meta, dict):
        raise MapFileError(f"{path}: content digest differs; not used")
    _record_host_verified(path, digest)
    return meta, arrays


@contextlib.contextmanager
def file_lock(path: Path) -> Iterator[None]:
    """An exclusive lock (flock) on `path` (created if absent): one process builds a derived
    file while the others wait, then map it."""
    with open(path, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def mapped_base_file(m: SplatMap) -> Path | None:
    """The base file `m`'s means are a memory map of, or None (a map in memory)."""
    a: object = m.means
    while a is not None:
        if isinstance(a, np.memmap):
            path = Path(str(a.filename))
            return path if re.fullmatch(r"base-[0-9a-f]{32}\.spm", path.name) else None
        a = getattr(a, "base", None)
    return None


def mapped_base_digest(m: SplatMap) -> str | None:
    """The base digest (its first 32 hex digits, as in the file name) of the base file `m`'s
    means are a memory map of, or None (a map in memory)."""
    path = mapped_base_file(m)
    return path.name[len("base-"):-len(".spm")] if path is not None else None


# ---------------------------------------------------------------------------- cleanup


def prune_mapdir(directory: str | os.PathLike[str], keep: int = 3, *, base_grace_s: float = 60.0) -> list[Path]:
    """Remove all but the newest `keep` version files and every base no remaining version file
    names and older than `base_grace_s` (a writer writes the base before its version file);
    the paths removed. (Temporary files of writers are left alone.)"""
    d = Path(directory)
    versions = list_versions(d)
    removed: list[Path] = []
    for _, p in versions[:-keep] if keep > 0 else versions:
        try:
            p.unlink()
            removed.append(p)
        except OSError:
            pass
    used: set[str] = set()
    for _, p in list_versions(d):
        try:
            used.add(str(read_header(p).get("base_file")))
        except (MapFileError, OSError):
            pass
    try:
        names = os.listdir(d)
    except OSError:
        names = []
    for name in names:
        derived = re.fullmatch(r"derived-([0-9a-f]{32})-[a-z0-9_]+\.spm(\.lock|\.verified)?", name)
        if derived and not any(u.startswith(f"base-{derived.group(1)}") for u in used):
            try:
                if time.time() - (d / name).stat().st_mtime >= base_grace_s:
                    (d / name).unlink()
                    removed.append(d / name)
            except OSError:
                pass
            continue
        if name.startswith("base-") and name.endswith(".spm.verified"):
            if not (d / name[: -len(".verified")]).exists():
                with contextlib.suppress(OSError):
                    (d / name).unlink()
                    removed.append(d / name)
            continue
        if name.startswith("base-") and name.endswith(".spm") and name not in used:
            try:
                if time.time() - (d / name).stat().st_mtime < base_grace_s:
                    continue
                (d / name).unlink()
                removed.append(d / name)
            except OSError:
                pass
    return removed
