"""Read and write 3DGS PLY files (Inria 3DGS, gsplat and nerfstudio splatfacto exports).

Layout (one `vertex` element, one row per splat, float32 little-endian):

    x y z  [nx ny nz]  f_dc_0..2  [f_rest_0..f_rest_{3K-1}]  opacity  scale_0..2  rot_0..3

f_rest is channel-major (all K red coefficients, then green, then blue), `opacity` is a
logit, `scale_*` are log standard deviations and `rot_*` is a quaternion (w, x, y, z) that
is not normalised. These are stored as they are in `SplatMap`; nothing is activated here.

Everything else in the vertex element (normals, a `pos_var` column, any other scalar
property) round-trips: `pos_var` goes to `SplatMap.pos_var`, the rest to `SplatMap.extra`
in file order with its own dtype. `write_ply` writes the standard order above, then
`pos_var`, then the other extras, as binary little-endian. A file written in that order
(every Inria/gsplat/splatfacto export, and the bundled donut scene) reads and writes back
byte for byte; comments and elements other than `vertex` are not kept.

The reader accepts `binary_little_endian`, `binary_big_endian` and `ascii` files. Elements
before `vertex` are skipped (in binary only if they have no list properties); elements
after it are ignored.
"""

from __future__ import annotations

import os
import queue
import re
import tempfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from shared.maps.splatmap import SplatMap

__all__ = ["PlyError", "read_ply", "write_ply"]


class PlyError(ValueError):
    """A PLY file that is not a readable 3DGS splat file; the message says what and where."""


# PLY scalar type name -> numpy type code (without byte order).
_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
# numpy dtype -> PLY type name used when writing.
_NUMPY_TO_PLY = {
    np.dtype("int8"): "char", np.dtype("uint8"): "uchar", np.dtype("int16"): "short",
    np.dtype("uint16"): "ushort", np.dtype("int32"): "int", np.dtype("uint32"): "uint",
    np.dtype("float32"): "float", np.dtype("float64"): "double",
}
_FORMATS = {"binary_little_endian": "<", "binary_big_endian": ">", "ascii": "ascii"}

_MEANS = ("x", "y", "z")
_NORMALS = ("nx", "ny", "nz")
_DC = ("f_dc_0", "f_dc_1", "f_dc_2")
_SCALES = ("scale_0", "scale_1", "scale_2")
_ROTS = ("rot_0", "rot_1", "rot_2", "rot_3")
_REQUIRED = _MEANS + _DC + ("opacity",) + _SCALES + _ROTS
_REST_RE = re.compile(r"f_rest_(\d+)$")
_NAME_RE = re.compile(r"[^\s]+$")


@dataclass
class _Element:
    name: str
    count: int
    props: list[tuple[str, Any, Any]]  # [(name, type code or None for a list, list spec str or None)]

    @property
    def has_list(self) -> bool:
        return any(code is None for _, code, _ in self.props)


# ----------------------------------------------------------------------------------------
# reading
# ----------------------------------------------------------------------------------------
def _parse_header(data: bytes, path: str) -> tuple[str, list[_Element], int]:
    """Return (format code, elements, byte offset of the body)."""
    if not (data.startswith(b"ply\n") or data.startswith(b"ply\r\n")):
        raise PlyError(f"{path}: not a PLY file (it does not start with the line 'ply')")
    m = re.search(rb"^end_header[ \t]*\r?\n", data[:1 << 24], flags=re.MULTILINE)
    if m is None:
        raise PlyError(f"{path}: bad PLY header: no 'end_header' line")
    try:
        header = data[:m.start()].decode("ascii")
    except UnicodeDecodeError as e:
        raise PlyError(f"{path}: bad PLY header: non-ASCII byte at offset {e.start}") from None
    fmt = None
    elements: list[_Element] = []
    for lineno, line in enumerate(header.splitlines()[1:], start=2):
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        key = words[0]
        if key == "format":
            if len(words) != 3 or words[1] not in _FORMATS:
                raise PlyError(f"{path}: bad PLY header line {lineno}: unknown format {line.strip()!r} "
                               f"(expected one of {', '.join(_FORMATS)})")
            if fmt is not None:
                raise PlyError(f"{path}: bad PLY header line {lineno}: a second 'format' line")
            fmt = _FORMATS[words[1]]
        elif key == "element":
            if len(words) != 3 or not words[2].isdigit():
                raise PlyError(f"{path}: bad PLY header line {lineno}: expected 'element <name> <count>', "
                               f"got {line.strip()!r}")
            if any(e.name == words[1] for e in elements):
                raise PlyError(f"{path}: bad PLY header line {lineno}: element {words[1]!r} declared twice")
            elements.append(_Element(words[1], int(words[2]), []))
        elif key == "property":
            if not elements:
                raise PlyError(f"{path}: bad PLY header line {lineno}: property before any element")
            el = elements[-1]
            if len(words) == 3:
                ptype, pname = words[1], words[2]
                if ptype not in _PLY_TYPES:
                    raise PlyError(f"{path}: bad PLY header line {lineno}: property {pname!r} of element "
                                   f"{el.name!r} has unknown type {ptype!r}")
                code, spec = _PLY_TYPES[ptype], None
            elif len(words) == 5 and words[1] == "list":
                for t in words[2:4]:
                    if t not in _PLY_TYPES:
                        raise PlyError(f"{path}: bad PLY header line {lineno}: list property {words[4]!r} "
                                       f"has unknown type {t!r}")
                pname, code, spec = words[4], None, f"list {words[2]} {words[3]}"
            else:
                raise PlyError(f"{path}: bad PLY header line {lineno}: cannot read {line.strip()!r}")
            if any(p[0] == pname for p in el.props):
                raise PlyError(f"{path}: bad PLY header: property {pname!r} of element {el.name!r} "
                               f"declared twice")
            el.props.append((pname, code, spec))
        else:
            raise PlyError(f"{path}: bad PLY header line {lineno}: unknown keyword {key!r}")
    if fmt is None:
        raise PlyError(f"{path}: bad PLY header: no 'format' line")
    return fmt, elements, m.end()


def _ply_type_name(code: str) -> str:
    return {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort", "i4": "int", "u4": "uint",
            "f4": "float", "f8": "double"}[code]


def _read_vertex_table(data: bytes | np.ndarray, fmt: str, elements: list[_Element], body: int,
                       path: str) -> np.ndarray:
    """The vertex element as a structured array (binary: a view of `data`, in the file's byte
    order; ascii: native)."""
    names = [e.name for e in elements]
    if "vertex" not in names:
        raise PlyError(f"{path}: no 'vertex' element (elements: {', '.join(names) or 'none'})")
    vi = names.index("vertex")
    vertex = elements[vi]
    for pname, code, spec in vertex.props:
        if code is None:
            raise PlyError(f"{path}: vertex property {pname!r} is a {spec}; a splat file has only "
                           f"scalar vertex properties")
    n = vertex.count
    if fmt == "ascii":
        return _read_vertex_ascii(data, elements, vi, body, path)
    dtype = np.dtype([(p, fmt + c) for p, c, _ in vertex.props])
    offset = body
    for el in elements[:vi]:
        if el.has_list:
            lists = [p for p, c, _ in el.props if c is None]
            raise PlyError(f"{path}: element {el.name!r} before 'vertex' has list properties "
                           f"({', '.join(lists)}); such binary files are not supported")
        offset += el.count * np.dtype([(p, fmt + c) for p, c, _ in el.props]).itemsize
    need = n * dtype.itemsize
    have = len(data) - offset
    if have < need:
        rows = max(have, 0) // dtype.itemsize if dtype.itemsize else 0
        raise PlyError(f"{path}: truncated file: vertex data needs {need} bytes ({n} rows of "
                       f"{dtype.itemsize} bytes) from offset {offset}, got {max(have, 0)} "
                       f"({rows} complete rows)")
    return np.frombuffer(data, dtype=dtype, count=n, offset=offset)


def _read_vertex_ascii(data: bytes | np.ndarray, elements: list[_Element], vi: int, body: int,
                       path: str) -> np.ndarray:
    vertex = elements[vi]
    lines = bytes(data[body:]).decode("ascii", errors="replace").splitlines()
    skip = sum(e.count for e in elements[:vi])  # one line per element instance
    rows = [ln for ln in lines[skip:skip + vertex.count]]
    if len(rows) < vertex.count:
        raise PlyError(f"{path}: truncated file: expected {vertex.count} vertex rows, got {len(rows)}")
    k = len(vertex.props)
    out = np.empty(vertex.count, dtype=[(p, "=" + c) for p, c, _ in vertex.props])
    values = np.empty((vertex.count, k), dtype=np.float64)
    for i, ln in enumerate(rows):
        tokens = ln.split()
        if len(tokens) != k:
            raise PlyError(f"{path}: vertex row {i}: expected {k} values, got {len(tokens)}")
        try:
            values[i] = [float(t) for t in tokens]
        except ValueError:
            raise PlyError(f"{path}: vertex row {i}: a value is not a number: {ln.strip()[:80]!r}") from None
    for j, (p, _c, _) in enumerate(vertex.props):
        out[p] = values[:, j]
    return out


def _homogeneous_view(table: np.ndarray) -> np.ndarray | None:
    """The structured vertex table as an [n, k] array when every property has the same float
    type, with no padding (a view, no copy), else None."""
    fields = table.dtype.fields
    if not fields or table.ndim != 1:
        return None
    types = {f[0] for f in fields.values()}
    if len(types) != 1:
        return None
    (t,) = types
    if not np.issubdtype(t, np.floating) or table.dtype.itemsize != t.itemsize * len(fields):
        return None
    offsets = sorted(f[1] for f in fields.values())
    if offsets != [j * t.itemsize for j in range(len(fields))] or \
            [fields[n][1] for n in table.dtype.names or ()] != offsets:
        return None
    return table.view(t).reshape(table.shape[0], len(fields)) if table.shape[0] else np.zeros((0, len(fields)), t)


def _float_column(table: np.ndarray | dict[str, np.ndarray], name: str, path: str) -> np.ndarray:
    col = table[name]
    if not np.issubdtype(col.dtype, np.floating):
        raise PlyError(f"{path}: property {name!r} has type {_ply_type_name(col.dtype.str[1:])}; "
                       f"expected float or double")
    bad = ~np.isfinite(col)
    if bad.any():
        row = int(np.argmax(bad))
        raise PlyError(f"{path}: property {name!r} is {col[row]} (not finite) at vertex row {row}")
    return col


def read_ply(path: str | os.PathLike[str], *, scale: float = 1.0, rotation: np.ndarray | None = None,
             translation: np.ndarray | None = None, min_opacity: float = 0.0) -> SplatMap:
    """Load a 3DGS PLY file as a `SplatMap`, optionally filtered and moved into the world frame.

    path: the .ply file.
    scale, rotation [3, 3], translation [3]: x_world = scale * R x_file + t, applied with
        `SplatMap.transformed` (means, orientations and sizes; normals in `extra` are rotated
        too). Exports are often in a normalised frame; this is where metres come from.
    min_opacity: drop splats whose opacity sigmoid(logit) is below this. The default 0.0
        keeps every splat, because ignoring splats removes obstacles from the safety
        barrier: whether faint splats may be ignored is a safety decision for the caller,
        not for a file loader.

    Raises PlyError naming the property, row or byte count for: a file that is not PLY or
    has a bad header, missing required properties, non-float required properties, NaN or
    infinite values, zero-norm quaternions, truncated data and a missing vertex element.
    """
    path_s = os.fspath(path)
    try:
        with open(path_s, "rb") as f:
            head = f.read(1 << 24)
        fmt, elements, body = _parse_header(head, path_s)
        data: bytes | np.ndarray = Path(path_s).read_bytes() if fmt == "ascii" else \
            np.memmap(path_s, dtype=np.uint8, mode="r") if os.path.getsize(path_s) else head
    except OSError as e:
        raise PlyError(f"{path_s}: cannot read: {e.strerror}") from None
    table = _read_vertex_table(data, fmt, elements, body, path_s)
    names = list(table.dtype.names or ())
    flat = _homogeneous_view(table)  # [n, k] of one float type (typical 3DGS files): read in one pass
    missing = [p for p in _REQUIRED if p not in names]
    if missing:
        raise PlyError(f"{path_s}: missing required vertex properties: {', '.join(missing)}")

    rest_idx = sorted(int(m.group(1)) for p in names if (m := _REST_RE.match(p)))
    if rest_idx != list(range(len(rest_idx))):
        gaps = sorted(set(range(max(rest_idx) + 1)) - set(rest_idx))
        raise PlyError(f"{path_s}: f_rest properties are not contiguous from f_rest_0: missing "
                       + ", ".join(f"f_rest_{i}" for i in gaps[:8]) + (" ..." if len(gaps) > 8 else ""))
    if len(rest_idx) % 3:
        raise PlyError(f"{path_s}: {len(rest_idx)} f_rest properties; expected a multiple of 3 "
                       f"(channel-major SH coefficients)")
    rest_names = [f"f_rest_{i}" for i in rest_idx]

    known = set(_REQUIRED) | set(rest_names) | {"pos_var"}
    if flat is not None:  # one float type, no padding (typical 3DGS files): one pass over the rows
        splat_map = _read_homogeneous(flat, names, rest_names, known, path_s)
    else:
        splat_map = _read_table(table, names, rest_names, known, path_s)
    if min_opacity != 0.0:
        splat_map = splat_map.filter_opacity(min_opacity)
    if scale != 1.0 or rotation is not None or translation is not None:
        splat_map = splat_map.transformed(scale=scale, rotation=rotation, translation=translation)
        if rotation is not None and all(k in splat_map.extra for k in _NORMALS):
            splat_map = _rotate_normals(splat_map, np.asarray(rotation, dtype=np.float64))
    return splat_map


_ROWS_PER_PASS = 1 << 17  # rows read together (~30 MB of a 3DGS PLY with SH degree 3)


def _read_homogeneous(flat: np.ndarray, names: list[str], rest_names: list[str], known: set[str],
                      path_s: str) -> SplatMap:
    """The map from an [n, k] view of the vertex table (one float type): the file's rows are
    copied block by block, each block checked (finite, quaternion norm) and split into the
    columns while it is in cache, so every page of the file is read once; then the map is made
    without checking again (SplatMap.from_checked). Blocks are read by up to 4 threads."""
    n = flat.shape[0]
    col = {p: j for j, p in enumerate(names)}
    groups: dict[str, list[str]] = {"means": list(_MEANS), "quats": list(_ROTS), "log_scales": list(_SCALES),
                                    "sh_dc": list(_DC), "opacity_logits": ["opacity"]}
    if rest_names:
        groups["sh_rest"] = rest_names
    if "pos_var" in col:
        groups["pos_var"] = ["pos_var"]
    out = {g: np.empty((n, len(cols)), dtype=np.float32) for g, cols in groups.items()}
    take: dict[str, slice | list[int]] = {}
    for g, cols in groups.items():
        idx = [col[c] for c in cols]
        take[g] = slice(idx[0], idx[0] + len(idx)) if idx == list(range(idx[0], idx[0] + len(idx))) else idx
    extra_names = [p for p in names if p not in known]
    extra = {p: np.empty(n, dtype=flat.dtype.newbyteorder("=")) for p in extra_names}
    # blocks in threads (numpy copies and checks without the GIL; each block writes its own rows).
    # Each worker's scratch is allocated here, once: temporaries made in the threads would stay in
    # their malloc arenas after the read (~70 MB).
    workers = max(1, min(4, os.cpu_count() or 1, -(-n // _ROWS_PER_PASS)))
    rows = min(n, _ROWS_PER_PASS)
    scratch: queue.SimpleQueue[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = queue.SimpleQueue()
    for _ in range(workers):
        scratch.put((np.empty((rows, flat.shape[1]), dtype=flat.dtype), np.empty((rows, flat.shape[1]), dtype=bool),
                     np.empty((rows, 4)), np.empty(rows)))

    def one_block(r0: int) -> tuple[np.ndarray, int]:
        """Rows [r0, r0 + _ROWS_PER_PASS): (columns with a non-finite value, first zero-norm row or -1)."""
        r1 = min(n, r0 + _ROWS_PER_PASS)
        buf, fin, q, nrm = scratch.get()
        try:
            block, finite, qb, nb = buf[: r1 - r0], fin[: r1 - r0], q[: r1 - r0], nrm[: r1 - r0]
            np.copyto(block, flat[r0:r1])  # the rows, contiguous (read from the file once)
            np.isfinite(block, out=finite)
            bad: np.ndarray = np.logical_not(finite.all(axis=0))
            for g, t in take.items():
                out[g][r0:r1] = block[:, t]
            for p in extra_names:
                extra[p][r0:r1] = block[:, col[p]]
            np.copyto(qb, out["quats"][r0:r1])
            np.einsum("ij,ij->i", qb, qb, out=nb)
            zero = nb < 1e-24  # norm < 1e-12
            return bad, (r0 + int(np.argmax(zero))) if zero.any() else -1
        finally:
            scratch.put((buf, fin, q, nrm))

    starts = range(0, n, _ROWS_PER_PASS)
    if workers > 1:
        with ThreadPoolExecutor(max_workers=workers) as pool:
            results = list(pool.map(one_block, starts))
    else:
        results = [one_block(r0) for r0 in starts]
    bad_cols = np.zeros(len(names), dtype=bool)
    for bad, _ in results:
        bad_cols |= bad
    zeros = [z for _, z in results if z >= 0]
    zero_row = min(zeros) if zeros else -1
    for j in np.flatnonzero(bad_cols)[:1]:  # the first bad column (in order), its first bad row named
        _float_column({names[j]: flat[:, j]}, names[j], path_s)
    if zero_row >= 0:
        raise PlyError(f"{path_s}: zero-norm quaternion (rot_0..rot_3 all ~0) at vertex row {zero_row}")
    pos_var = out["pos_var"].reshape(n) if "pos_var" in out else None
    if pos_var is not None and (pos_var < 0).any():
        raise PlyError(f"{path_s}: property 'pos_var' is negative at vertex row {int(np.argmax(pos_var < 0))}")
    return SplatMap.from_checked(means=out["means"], quats=out["quats"], log_scales=out["log_scales"],
                                 opacity_logits=out["opacity_logits"].reshape(n), sh_dc=out["sh_dc"],
                                 sh_rest=out.get("sh_rest"), pos_var=pos_var, extra=extra)


def _read_table(table: np.ndarray, names: list[str], rest_names: list[str], known: set[str],
                path_s: str) -> SplatMap:
    """The map from a structured vertex table of mixed property types (column by column)."""
    for p in names:
        if p in _REQUIRED or p in rest_names or p == "pos_var" or np.issubdtype(table[p].dtype, np.floating):
            _float_column(table, p, path_s)

    def stack(cols: tuple[str, ...] | list[str]) -> np.ndarray:
        return np.stack([table[c] for c in cols], axis=1).astype(np.float32)

    quats = stack(_ROTS)
    q64 = quats.astype(np.float64)
    zero = np.einsum("ij,ij->i", q64, q64) < 1e-24  # norm < 1e-12
    del q64
    if zero.any():
        raise PlyError(f"{path_s}: zero-norm quaternion (rot_0..rot_3 all ~0) at vertex row "
                       f"{int(np.argmax(zero))}")
    pos_var = None
    if "pos_var" in names:
        pos_var = table["pos_var"].astype(np.float32)
        if (pos_var < 0).any():
            raise PlyError(f"{path_s}: property 'pos_var' is negative at vertex row "
                           f"{int(np.argmax(pos_var < 0))}")
    extra = {p: np.ascontiguousarray(table[p], dtype=table.dtype[p].newbyteorder("="))
             for p in names if p not in known}
    return SplatMap(means=stack(_MEANS), quats=quats, log_scales=stack(_SCALES),
                    opacity_logits=table["opacity"].astype(np.float32), sh_dc=stack(_DC),
                    sh_rest=stack(rest_names) if rest_names else None, pos_var=pos_var, extra=extra)


def _rotate_normals(splat_map: SplatMap, R: np.ndarray) -> SplatMap:
    """Rotate the nx ny nz extras (directions: rotated, not scaled or moved)."""
    nrm = np.stack([np.asarray(splat_map.extra[k], dtype=np.float64) for k in _NORMALS], axis=1) @ R.T
    extra = dict(splat_map.extra)
    for j, k in enumerate(_NORMALS):
        extra[k] = nrm[:, j].astype(np.asarray(splat_map.extra[k]).dtype)
    return SplatMap(means=splat_map.means, quats=splat_map.quats, log_scales=splat_map.log_scales,
                    opacity_logits=splat_map.opacity_logits, sh_dc=splat_map.sh_dc,
                    sh_rest=splat_map.sh_rest, pos_var=splat_map.pos_var, extra=extra)


# ----------------------------------------------------------------------------------------
# writing
# ----------------------------------------------------------------------------------------
def write_ply(path: str | os.PathLike[str], splat_map: SplatMap) -> None:
    """Write `splat_map` as a binary little-endian 3DGS PLY file.

    Property order: x y z, [nx ny nz if all three are in `extra`], f_dc_0..2,
    [f_rest_0..], opacity, scale_0..2, rot_0..3, [pos_var], then the other extras in dict
    order (each with its own dtype: float32 -> float, float64 -> double, integer types as
    PLY integers). The file is written to a temporary name and renamed into place, so a
    reader never sees half a map.
    """
    n = len(splat_map)
    columns: list[tuple[str, np.ndarray]] = []
    columns += [(k, splat_map.means[:, j]) for j, k in enumerate(_MEANS)]
    extra = dict(splat_map.extra)
    if all(k in extra for k in _NORMALS):
        columns += [(k, np.asarray(extra.pop(k))) for k in _NORMALS]
    columns += [(k, splat_map.sh_dc[:, j]) for j, k in enumerate(_DC)]
    if splat_map.sh_rest is not None:
        columns += [(f"f_rest_{j}", splat_map.sh_rest[:, j]) for j in range(splat_map.sh_rest.shape[1])]
    columns.append(("opacity", splat_map.opacity_logits))
    columns += [(k, splat_map.log_scales[:, j]) for j, k in enumerate(_SCALES)]
    columns += [(k, splat_map.quats[:, j]) for j, k in enumerate(_ROTS)]
    if splat_map.pos_var is not None:
        columns.append(("pos_var", splat_map.pos_var))
    columns += [(k, np.asarray(v)) for k, v in extra.items()]

    seen: set[str] = set()
    fields, header = [], ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    for name, col in columns:
        if not isinstance(name, str) or not _NAME_RE.match(name):
            raise PlyError(f"extra property name {name!r}: a PLY property name must be non-empty "
                           f"and have no whitespace")
        if name in seen:
            raise PlyError(f"property {name!r} would be written twice (an extra shadows a standard "
                           f"or pos_var property)")
        seen.add(name)
        ptype = _NUMPY_TO_PLY.get(col.dtype)
        if ptype is None:
            raise PlyError(f"extra property {name!r} has dtype {col.dtype}, which PLY cannot store")
        fields.append((name, col.dtype.newbyteorder("<")))
        header.append(f"property {ptype} {name}")
    header.append("end_header")
    table = np.empty(n, dtype=fields)
    for name, col in columns:
        table[name] = col

    path_s = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path_s))
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".ply", dir=directory)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(("\n".join(header) + "\n").encode("ascii"))
            f.write(table.tobytes())
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; a map file is meant to be shared
        os.replace(tmp, path_s)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
