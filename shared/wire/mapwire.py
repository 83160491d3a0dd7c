"""A splat map on the wire: chunks, region bodies, fetching.

A map travels as *chunks* (replies to `map.query` {"op": "chunk", "k", "chunk_size"}),
each a body of rows [start, start + n) of every stored array:

    {"version": int,            # map version the chunk was cut from (all chunks must agree)
     "k": int,                  # chunk index, 0 <= k < n_chunks
     "n_chunks": int,           # ceil(n_total / chunk_size), at least 1
     "start": int,              # first row of the chunk
     "n_total": int,            # splats in the whole map
     "chunk_size": int,
     "means": f4[n, 3], "quats": f4[n, 4], "log_scales": f4[n, 3],
     "opacity_logits": f4[n], "sh_dc": f4[n, 3],
     "sh_rest": f4[n, 3K]       # only if the map has SH rest
     "pos_var": f4[n]           # only if the map has a belief variance
     "extra": {name: [n]}}      # only if the map has other PLY properties

Arrays keep their stored dtype (float32), so a fetched map is bitwise equal to the
served one (`SplatMap.equals`). 50K splats with SH degree 3 is ~12 MB per chunk.

The content digest the map store reports is shared.maps.digest.map_digest; where "the map"
comes from (a scene or a PLY) is shared.maps.source.

`fetch_map(node, keys)` pulls the current map from the map store (summary, then every
chunk), checks every chunk carries the summary's version and the digest matches, and
starts over if the map changed mid-fetch. With a host map directory (shared.maps.mapfile;
$SPLATPILOT_MAP_DIR, else $SPLATPILOT_LOG_DIR/maps) it first maps the version's file there
(written by the map store, shared by every process of the host) and, when that file is
absent, writes it from the chunks it fetched.
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from shared.maps.digest import ARRAY_FIELDS, OPTIONAL_FIELDS, map_digest
from shared.maps.mapfile import default_map_dir, find_version, open_mapfile, prune_mapdir, write_mapfile
from shared.maps.mapformat import MapFileError
from shared.maps.splatmap import SplatMap

if TYPE_CHECKING:
    from shared.wire.keys import Keys
    from shared.wire.node import ServiceNode

__all__ = [
    "DEFAULT_CHUNK_SIZE",
    "MAX_CHUNK_SIZE",
    "MapFetchError",
    "map_arrays",
    "map_chunk",
    "map_to_chunks",
    "map_from_chunks",
    "map_from_arrays",
    "fetch_map",
]

log = logging.getLogger("splatpilot.mapwire")

DEFAULT_CHUNK_SIZE = 50_000
MAX_CHUNK_SIZE = 200_000  # ~48 MB per reply with SH degree 3


class MapFetchError(RuntimeError):
    """The map could not be fetched (no map store, error replies, or it kept changing)."""


# ---------------------------------------------------------------------------- chunks


def map_arrays(m: SplatMap, index: slice | np.ndarray) -> dict[str, Any]:
    """The stored arrays of the rows `index` (a slice gives views, no copy)."""
    body: dict[str, Any] = {name: getattr(m, name)[index] for name in ARRAY_FIELDS}
    if m.sh_rest is not None:
        body["sh_rest"] = m.sh_rest[index]
    if m.pos_var is not None:
        body["pos_var"] = m.pos_var[index]
    if m.extra:
        body["extra"] = {k: np.asarray(v)[index] for k, v in m.extra.items()}
    return body


def n_chunks_of(n_total: int, chunk_size: int) -> int:
    return max(1, -(-n_total // chunk_size))


def _check_chunk_size(chunk_size: Any) -> int:
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, (int, np.integer)):
        raise ValueError(f"chunk_size: expected an integer, got {type(chunk_size).__name__}")
    if not 1 <= int(chunk_size) <= MAX_CHUNK_SIZE:
        raise ValueError(f"chunk_size: expected 1..{MAX_CHUNK_SIZE}, got {chunk_size}")
    return int(chunk_size)


def map_chunk(m: SplatMap, version: int, k: int, chunk_size: int = DEFAULT_CHUNK_SIZE) -> dict[str, Any]:
    """Chunk `k` of `m` (see the module docstring); ValueError for a bad k or chunk_size."""
    chunk_size = _check_chunk_size(chunk_size)
    n = len(m)
    n_chunks = n_chunks_of(n, chunk_size)
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 0 <= int(k) < n_chunks:
        raise ValueError(f"k: expected a chunk index in 0..{n_chunks - 1}, got {k!r}")
    k = int(k)
    start = k * chunk_size
    stop = min(n, start + chunk_size)
    return {"version": int(version), "k": k, "n_chunks": n_chunks, "start": start, "n_total": n,
            "chunk_size": chunk_size, **map_arrays(m, slice(start, stop))}


def map_to_chunks(m: SplatMap, version: int, chunk_size: int = DEFAULT_CHUNK_SIZE) -> list[dict[str, Any]]:
    """Every chunk of `m`, in order."""
    chunk_size = _check_chunk_size(chunk_size)
    return [map_chunk(m, version, k, chunk_size) for k in range(n_chunks_of(len(m), chunk_size))]


def map_from_arrays(body: dict[str, Any]) -> SplatMap:
    """A SplatMap from a body carrying the array fields (a chunk or a region reply)."""
    missing = [f for f in ARRAY_FIELDS if f not in body]
    if missing:
        raise ValueError(f"map body: missing array field(s) {missing}")
    extra = body.get("extra") or {}
    if not isinstance(extra, dict):
        raise ValueError(f"map body: extra must be a map, got {type(extra).__name__}")
    return SplatMap(**{f: np.asarray(body[f]) for f in ARRAY_FIELDS},
                    sh_rest=None if body.get("sh_rest") is None else np.asarray(body["sh_rest"]),
                    pos_var=None if body.get("pos_var") is None else np.asarray(body["pos_var"]),
                    extra={k: np.asarray(v) for k, v in extra.items()})


def map_from_chunks(chunks: list[dict[str, Any]]) -> SplatMap:
    """Reassemble a map from all of its chunks (any order). ValueError naming what is wrong:
    chunks of different versions or maps, missing or repeated chunks, rows that do not
    tile [0, n_total), or optional arrays present in some chunks only."""
    if not chunks:
        raise ValueError("map_from_chunks: no chunks")
    for c in chunks:
        missing = [f for f in ("version", "k", "n_chunks", "start", "n_total", *ARRAY_FIELDS) if f not in c]
        if missing:
            raise ValueError(f"map_from_chunks: a chunk lacks {missing}")
    versions = {c["version"] for c in chunks}
    if len(versions) != 1:
        raise ValueError(f"map_from_chunks: chunks of different versions {sorted(versions)}")
    n_total = {c["n_total"] for c in chunks}
    n_chunks = {c["n_chunks"] for c in chunks}
    if len(n_total) != 1 or len(n_chunks) != 1:
        raise ValueError(f"map_from_chunks: chunks disagree on n_total {sorted(n_total)} / n_chunks {sorted(n_chunks)}")
    (n,), (nc,) = n_total, n_chunks
    ks = sorted(c["k"] for c in chunks)
    if ks != list(range(nc)):
        raise ValueError(f"map_from_chunks: expected chunks 0..{nc - 1} once each, got {ks}")
    chunks = sorted(chunks, key=lambda c: c["k"])
    row = 0
    for c in chunks:
        rows = len(c["means"])
        if c["start"] != row:
            raise ValueError(f"map_from_chunks: chunk {c['k']} starts at row {c['start']}, expected {row}")
        row += rows
    if row != n:
        raise ValueError(f"map_from_chunks: chunks hold {row} rows, n_total is {n}")
    for f in OPTIONAL_FIELDS + ("extra",):
        present = {f in c and c[f] is not None for c in chunks}
        if len(present) != 1:
            raise ValueError(f"map_from_chunks: {f!r} is present in some chunks only")
    extra_keys = {tuple(sorted(c.get("extra") or {})) for c in chunks}
    if len(extra_keys) != 1:
        raise ValueError("map_from_chunks: chunks disagree on the extra properties")

    def cat(name: str, extra_key: str | None = None) -> np.ndarray:
        """Field `name` (or extra[extra_key]) of every chunk, concatenated in chunk order."""
        parts = [np.asarray(c[name] if extra_key is None else c[name][extra_key]) for c in chunks]
        return parts[0] if len(parts) == 1 else np.concatenate(parts)

    body: dict[str, Any] = {f: cat(f) for f in ARRAY_FIELDS}
    for f in OPTIONAL_FIELDS:
        if chunks[0].get(f) is not None:
            body[f] = cat(f)
    (keys,) = extra_keys
    if keys:
        body["extra"] = {k: cat("extra", k) for k in keys}
    return map_from_arrays(body)


# ---------------------------------------------------------------------------- fetching


def _one_reply(replies: list[dict[str, Any]], what: str) -> dict[str, Any]:
    if not replies:
        raise MapFetchError(f"{what}: no reply (is the map store running?)")
    if len(replies) > 1:
        log.warning("%s: %d replies (more than one map store?); using the first", what, len(replies))
    r = replies[0]
    if r.get("ok") is not True:
        raise MapFetchError(f"{what}: the map store answered an error: {r.get('error')}")
    return r


def _from_map_dir(map_dir: Path, version: int, digest: str) -> SplatMap | None:
    """The version's map file in `map_dir`, memory-mapped, or None (absent or unusable)."""
    path = find_version(map_dir, version, digest)
    if path is None:
        return None
    try:
        got_version, m = open_mapfile(path)
    except (MapFileError, OSError) as e:
        log.warning("fetch_map: map file %s not used: %s", path, e)
        return None
    return m if got_version == version else None


def _to_map_dir(map_dir: Path, version: int, m: SplatMap, digest: str | None) -> SplatMap:
    """Write the fetched version into `map_dir` and map it back (the fetched copy is then
    dropped: this process shares the file's pages); `m` itself if that fails."""
    try:
        path = write_mapfile(m, map_dir, version, digest=digest)
        _, mapped = open_mapfile(path)
        prune_mapdir(map_dir, keep=MAP_DIR_KEEP)
    except (MapFileError, OSError, ValueError) as e:
        log.warning("fetch_map: cannot write version %d into the map dir %s: %s", version, map_dir, e)
        return m
    return mapped


MAP_DIR_KEEP = 3  # version files a map dir keeps (the newest); older ones are removed


def fetch_map(node: ServiceNode, keys: Keys, timeout: float = 10.0, *, chunk_size: int = DEFAULT_CHUNK_SIZE,
              tries: int = 3, verify_digest: bool = True,
              map_dir: str | os.PathLike[str] | None | Literal[False] = None) -> tuple[int, SplatMap]:
    """Fetch the current map from the map store: (version, map).

    node: an open shared.wire.node.ServiceNode; keys: its shared.wire.keys.Keys. Asks the summary;
    if the host's map directory (`map_dir`; None: shared.maps.mapfile.default_map_dir(), from
    $SPLATPILOT_MAP_DIR / $SPLATPILOT_LOG_DIR; False: none) holds that version's file (the map
    store writes every version there), the map is that file, memory-mapped read-only (digest
    checked; the pages are shared with every process on the host that maps it). Otherwise it
    asks each chunk of `chunk_size` splats, and writes the version's file into the map dir (so
    the other processes of a host without a map store share it too). If a chunk carries
    another version than the summary (the map was updated mid-fetch) or the digest of the
    reassembled map differs, it starts over, at most `tries` times. `timeout` bounds the
    whole call [s]. Raises MapFetchError.
    """
    if map_dir is None:
        local = default_map_dir()
    else:
        local = Path(map_dir) if map_dir is not False else None
    chunk_size = _check_chunk_size(chunk_size)
    deadline = time.monotonic() + timeout
    last = "no attempt"

    def remaining() -> float:
        left = deadline - time.monotonic()
        if left <= 0:
            raise MapFetchError(f"fetch_map: timed out after {timeout} s ({last})")
        return left

    for attempt in range(1, tries + 1):
        summary = _one_reply(node.get(keys.map_query, "map.query", {"op": "summary"}, timeout=remaining()),
                             "fetch_map: summary")
        version = summary["version"]
        digest = summary.get("digest")
        if local is not None and isinstance(digest, str):
            mapped = _from_map_dir(local, int(version), digest)
            if mapped is not None and len(mapped) == summary["n_splats"]:
                return int(version), mapped
        chunks: list[dict[str, Any]] = []
        n_chunks = 1
        k = 0
        changed = False
        while k < n_chunks:
            c = _one_reply(node.get(keys.map_query, "map.query",
                                    {"op": "chunk", "k": k, "chunk_size": chunk_size}, timeout=remaining()),
                           f"fetch_map: chunk {k}")
            if c.get("version") != version:
                last = f"attempt {attempt}: version changed {version} -> {c.get('version')} at chunk {k}"
                changed = True
                break
            n_chunks = int(c["n_chunks"])
            chunks.append(c)
            k += 1
        if changed:
            log.info("fetch_map: %s; starting over", last)
            continue
        m = map_from_chunks(chunks)
        if len(m) != summary["n_splats"]:
            raise MapFetchError(f"fetch_map: got {len(m)} splats, the summary says {summary['n_splats']}")
        if verify_digest and summary.get("digest") is not None and map_digest(m) != summary["digest"]:
            last = f"attempt {attempt}: digest mismatch at version {version}"
            log.info("fetch_map: %s; starting over", last)
            continue
        if local is not None:
            m = _to_map_dir(local, int(version), m, digest if verify_digest and isinstance(digest, str) else None)
        return int(version), m
    raise MapFetchError(f"fetch_map: the map kept changing ({tries} tries; {last})")
