"""The map file format: one file of named arrays behind a JSON header, memory-mappable.

Layout of a file (little-endian):

    magic   16 bytes  b"SPLATPILOT-MAP1\\n"
    hlen    8 bytes   u64, length of the JSON header
    header  hlen      JSON {format, kind: "base" | "version" | "derived", n, columns: [{name, dtype,
                      shape, offset, nbytes}], file_size, base_digest, [digest, version, base_file, meta]}
    blocks            each column's C-order bytes at its offset (64-byte aligned)

`write_file(path, header, columns)` writes one (temporary name, fsync, rename: a reader sees
the whole file or none; made read-only). `read_header(path)` checks the magic, header and file
size (a torn or garbled file raises MapFileError); `map_columns(path, header)` maps every column
read-only (np.memmap, mode "r": the operating system shares the pages between every process
that maps the file). `release_pages` drops a process's resident pages of such maps.

What the files of a map directory hold, and how their digests are checked, is
shared.maps.mapfile.
"""

from __future__ import annotations

import contextlib
import json
import mmap
import struct
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from shared.osutil import atomic_write

__all__ = ["MAGIC", "FORMAT", "ALIGN", "MapFileError", "layout", "align", "write_file", "read_header",
           "map_columns", "mappings", "release_pages"]

MAGIC = b"SPLATPILOT-MAP1\n"
FORMAT = 1
ALIGN = 64


class MapFileError(RuntimeError):
    """A map file that cannot be used: missing, torn, garbled, or its content digest differs."""


def layout(header: dict[str, Any], cols: list[tuple[str, np.ndarray]]) -> tuple[bytes, list[int]]:
    """The header bytes (with offsets and file_size filled in) and each column's offset."""
    pad = 0
    while True:  # the offsets depend on the header length, which depends on the offsets' digits
        meta = []
        hlen = len(json.dumps({**header, "columns": [], "file_size": 0})) + pad
        off = align(len(MAGIC) + 8 + hlen + 200 * max(1, len(cols)))
        offsets = []
        for name, a in cols:
            if a.dtype.hasobject:
                raise ValueError(f"map file: column {name!r} has dtype {a.dtype} (object); not storable")
            offsets.append(off)
            meta.append({"name": name, "dtype": a.dtype.str, "shape": list(a.shape), "offset": off,
                         "nbytes": int(a.nbytes)})
            off = align(off + a.nbytes)
        text = json.dumps({**header, "columns": meta, "file_size": off}).encode()
        if len(MAGIC) + 8 + len(text) <= (offsets[0] if offsets else off):
            return text, offsets
        pad += 4096


def align(x: int) -> int:
    return -(-x // ALIGN) * ALIGN


def write_file(path: Path, header: dict[str, Any], cols: list[tuple[str, np.ndarray]]) -> None:
    text, offsets = layout(header, cols)

    def write(f: BinaryIO) -> None:
        f.write(MAGIC + struct.pack("<Q", len(text)) + text)
        for (_, a), off in zip(cols, offsets, strict=True):
            f.seek(off)
            f.write(memoryview(a.reshape(-1).view(np.uint8)))  # type: ignore[arg-type]
        f.truncate(json.loads(text)["file_size"])

    atomic_write(path, write, mode=0o444)


def read_header(path: Path) -> dict[str, Any]:
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            head = f.read(len(MAGIC) + 8)
            if len(head) < len(MAGIC) + 8 or head[:len(MAGIC)] != MAGIC:
                raise MapFileError(f"{path}: not a splatpilot map file (bad magic)")
            (hlen,) = struct.unpack("<Q", head[len(MAGIC):])
            if hlen > min(size, 1 << 24):
                raise MapFileError(f"{path}: garbled header length {hlen}")
            text = f.read(hlen)
    except FileNotFoundError as e:
        raise MapFileError(f"{path}: no such map file") from e
    try:
        header = json.loads(text)
    except ValueError as e:
        raise MapFileError(f"{path}: garbled header ({e})") from e
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        fmt = header.get("format") if isinstance(header, dict) else None
        raise MapFileError(f"{path}: unknown map file format {fmt!r}")
    if header.get("file_size") != size:
        raise MapFileError(f"{path}: torn map file: {size} bytes, the header says {header.get('file_size')}")
    return header


def map_columns(path: Path, header: dict[str, Any], rows: bool = True) -> dict[str, np.ndarray]:
    """Every column as a read-only memory map; `rows`: each must have header["n"] rows."""
    n = header.get("n")
    out: dict[str, np.ndarray] = {}
    for c in header.get("columns", []):
        try:
            dtype = np.dtype(c["dtype"])
            shape = tuple(int(s) for s in c["shape"])
            off, nbytes = int(c["offset"]), int(c["nbytes"])
        except (KeyError, TypeError, ValueError) as e:
            raise MapFileError(f"{path}: garbled column entry {c!r}") from e
        if dtype.hasobject or not shape or (rows and shape[0] != n) or int(np.prod(shape)) * dtype.itemsize != nbytes \
                or off % ALIGN or off + nbytes > header["file_size"]:
            raise MapFileError(f"{path}: column {c.get('name')!r} does not fit the file (shape {list(shape)}, "
                               f"offset {off}, {nbytes} bytes)")
        if nbytes == 0:
            out[str(c["name"])] = np.zeros(shape, dtype)
        else:
            out[str(c["name"])] = np.memmap(path, dtype=dtype, mode="r", offset=off, shape=shape)
    return out


def mappings(arrays: list[np.ndarray | None]) -> list[Any]:
    """The distinct mmap objects under the memory-mapped arrays among `arrays`."""
    out: dict[int, Any] = {}
    for a in arrays:
        x: object = a
        while x is not None:
            if isinstance(x, np.memmap):
                mm = getattr(x, "_mmap", None)
                if mm is not None:
                    out[id(mm)] = mm
                break
            x = getattr(x, "base", None)
    return list(out.values())


def release_pages(arrays: list[np.ndarray | None]) -> None:
    """Drop this process's resident pages of the memory-mapped `arrays` (madvise MADV_DONTNEED
    on their read-only shared file mappings). The pages stay in the page cache (reclaimable,
    shared) and fault back in where an array is read, so a process's resident and
    proportional set size count what it uses after, not what a digest check read once (e.g.
    the SH coefficients, three quarters of a base file, which only the map store serves)."""
    advice = getattr(mmap, "MADV_DONTNEED", None)
    if advice is None:
        return
    for mm in mappings(arrays):
        with contextlib.suppress(OSError, ValueError):
            mm.madvise(advice)
