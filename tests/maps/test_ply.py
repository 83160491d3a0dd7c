"""shared/maps/ply.py: reading the real donut scene, exact round trips, errors, transforms."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from shared.maps.data import DONUT_PLY_NAME, data_path, missing_reason
from shared.maps.ply import PlyError, read_ply, write_ply
from shared.maps.splatmap import SplatMap, quat_to_rotmat

DONUT = data_path(DONUT_PLY_NAME)  # $SPLATPILOT_DATA/donut_mip_splatting.ply, else <repo>/data/...
needs_donut = pytest.mark.skipif(missing_reason(DONUT_PLY_NAME) is not None,
                                 reason=missing_reason(DONUT_PLY_NAME) or "")

STD = (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
       + [f"f_rest_{i}" for i in range(45)]
       + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"])


def _table(n: int = 50, props=STD, seed: int = 0, types=None) -> np.ndarray:
    """A synthetic vertex table with plausible 3DGS values."""
    rng = np.random.default_rng(seed)
    types = types or {}
    t = np.empty(n, dtype=[(p, types.get(p, "<f4")) for p in props])
    for p in props:
        if p.startswith("rot_"):
            t[p] = rng.normal(size=n) * 2.0  # not normalised, as trained
        elif p.startswith("scale_"):
            t[p] = rng.uniform(-7, -2, n)
        elif np.dtype(t.dtype[p]).kind in "iu":
            t[p] = rng.integers(0, 100, n)
        else:
            t[p] = rng.normal(size=n)
    return t


def _write_raw(path: Path, table: np.ndarray, fmt: str = "binary_little_endian",
               before: str = "", after: str = "", body_before: bytes = b"", body_after: bytes = b"",
               names=None) -> None:
    """Write a PLY file by hand (independent of write_ply)."""
    kinds = {"f4": "float", "f8": "double", "u1": "uchar", "i4": "int", "i2": "short"}
    lines = ["ply", f"format {fmt} 1.0", "comment written by a test"]
    lines.append(before) if before else None
    lines.append(f"element vertex {len(table)}")
    for p in names or table.dtype.names:
        lines.append(f"property {kinds[table.dtype[p].str[1:]]} {p}")
    lines.append(after) if after else None
    lines.append("end_header")
    head = ("\n".join(lines) + "\n").encode("ascii")
    if fmt == "ascii":
        rows = "\n".join(" ".join(repr(float(v)) if table.dtype[i].kind == "f" else str(int(v))
                                  for i, v in enumerate(r)) for r in table.tolist()) + "\n"
        path.write_bytes(head + body_before + rows.encode("ascii") + body_after)
    else:
        order = ">" if fmt == "binary_big_endian" else "<"
        path.write_bytes(head + body_before + table.astype(table.dtype.newbyteorder(order)).tobytes()
                         + body_after)


# ----------------------------------------------------------------------------------------
# the real donut
# ----------------------------------------------------------------------------------------
@needs_donut
def test_donut_loads():
    m = read_ply(DONUT)
    assert len(m) == 45624
    assert m.sh_rest is None and m.extra == {} and m.pos_var is None
    for a in (m.means, m.quats, m.log_scales, m.opacity_logits, m.sh_dc):
        assert a.dtype == np.float32 and np.isfinite(a).all()
    lo, hi = m.bounds()
    span = hi - lo
    assert 0.15 < span[:2].max() < 0.3  # "about 0.2 m across"
    assert np.allclose(np.linalg.norm(m.unit_quats, axis=1), 1.0)
    assert ((m.opacities > 0) & (m.opacities < 1)).all()


@needs_donut
def test_donut_round_trip_is_byte_exact(tmp_path):
    out = tmp_path / "donut.ply"
    write_ply(out, read_ply(DONUT))
    assert out.read_bytes() == DONUT.read_bytes()


@needs_donut
def test_donut_values_match_raw_bytes():
    """The parsed columns are the raw float32s of the file (no activation, no reorder)."""
    data = DONUT.read_bytes()
    body = data.index(b"end_header\n") + len(b"end_header\n")
    raw = np.frombuffer(data, dtype="<f4", offset=body).reshape(45624, 14)
    m = read_ply(DONUT)
    assert np.array_equal(m.means, raw[:, 0:3])
    assert np.array_equal(m.sh_dc, raw[:, 3:6])
    assert np.array_equal(m.opacity_logits, raw[:, 6])
    assert np.array_equal(m.log_scales, raw[:, 7:10])
    assert np.array_equal(m.quats, raw[:, 10:14])


# ----------------------------------------------------------------------------------------
# synthetic files
# ----------------------------------------------------------------------------------------
def test_synthetic_rest_and_normals_round_trip(tmp_path):
    table = _table(64)
    src = tmp_path / "src.ply"
    _write_raw(src, table)
    m = read_ply(src)
    assert m.sh_rest.shape == (64, 45)
    assert list(m.extra) == ["nx", "ny", "nz"]
    assert np.array_equal(m.sh_rest, np.stack([table[f"f_rest_{i}"] for i in range(45)], axis=1))
    assert np.array_equal(m.quats[:, 0], table["rot_0"])
    out = tmp_path / "out.ply"
    write_ply(out, m)
    # the source had a comment line; beyond it, the bytes are the same
    expect = src.read_bytes().replace(b"comment written by a test\n", b"")
    assert out.read_bytes() == expect
    assert read_ply(out).equals(m)


def test_other_properties_go_to_extra_in_file_order_and_round_trip(tmp_path):
    props = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1",
             "scale_2", "rot_0", "rot_1", "rot_2", "rot_3", "zeta", "alpha", "label"]
    table = _table(20, props, types={"alpha": "<f8", "label": "u1"})
    src = tmp_path / "src.ply"
    _write_raw(src, table)
    m = read_ply(src)
    assert list(m.extra) == ["zeta", "alpha", "label"]
    assert m.extra["alpha"].dtype == np.float64 and m.extra["label"].dtype == np.uint8
    out = tmp_path / "out.ply"
    write_ply(out, m)
    assert out.read_bytes() == src.read_bytes().replace(b"comment written by a test\n", b"")


def test_pos_var_round_trips(tmp_path):
    m = read_ply(_dc_file(tmp_path))
    pv = np.linspace(0, 1e-3, len(m)).astype(np.float32)
    out = tmp_path / "pv.ply"
    write_ply(out, m.with_pos_var(pv))
    back = read_ply(out)
    assert np.array_equal(back.pos_var, pv) and back.extra == {}


@pytest.mark.parametrize("fmt", ["ascii", "binary_big_endian"])
def test_other_formats_read_the_same_values(tmp_path, fmt):
    table = _table(30)
    a, b = tmp_path / "le.ply", tmp_path / "other.ply"
    _write_raw(a, table)
    _write_raw(b, table, fmt=fmt)
    assert read_ply(b).equals(read_ply(a))


def test_elements_before_and_after_vertex_are_skipped(tmp_path):
    table = _table(10)
    cam = np.arange(6, dtype="<f4").tobytes()  # one 'camera' row of 6 floats
    faces = b"\x03" + np.arange(3, dtype="<i4").tobytes()
    src = tmp_path / "multi.ply"
    _write_raw(src, table,
               before="element camera 1\n" + "\n".join(f"property float c{i}" for i in range(6)),
               after="element face 1\nproperty list uchar int vertex_indices",
               body_before=cam, body_after=faces)
    ref = tmp_path / "plain.ply"
    _write_raw(ref, table)
    assert read_ply(src).equals(read_ply(ref))


def test_ascii_elements_before_vertex_are_skipped(tmp_path):
    table = _table(5)
    src, ref = tmp_path / "a.ply", tmp_path / "b.ply"
    _write_raw(src, table, fmt="ascii", before="element camera 2\nproperty float c0",
               body_before=b"1.0\n2.0\n")
    _write_raw(ref, table)
    assert read_ply(src).equals(read_ply(ref))


# ----------------------------------------------------------------------------------------
# errors
# ----------------------------------------------------------------------------------------
def _dc_file(tmp_path, n=12, **kw) -> Path:
    props = [p for p in STD if not p.startswith(("f_rest", "n"))]
    table = _table(n, props)
    for k, v in kw.items():
        table[k[:-4] if k.endswith("_row") else k] = v
    p = tmp_path / "dc.ply"
    _write_raw(p, table)
    return p


def _expect(path, *fragments):
    with pytest.raises(PlyError) as err:
        read_ply(path)
    for f in fragments:
        assert f in str(err.value), (f, str(err.value))
    return err.value


def test_not_a_ply(tmp_path):
    p = tmp_path / "x.ply"
    p.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(100))
    _expect(p, "not a PLY")


def test_no_end_header(tmp_path):
    p = tmp_path / "x.ply"
    p.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\n")
    _expect(p, "end_header")


@pytest.mark.parametrize("line, fragment", [
    ("format binary_middle_endian 1.0", "unknown format"),
    ("element vertex many", "element <name> <count>"),
    ("property float16 x", "unknown type 'float16'"),
    ("frobnicate", "unknown keyword 'frobnicate'"),
])
def test_bad_header_lines(tmp_path, line, fragment):
    good = (_dc_file(tmp_path)).read_bytes()
    head, body = good.split(b"end_header\n", 1)
    lines = head.decode().splitlines()
    if line.startswith("format"):
        lines[1] = line
    elif line.startswith("element"):
        lines[3] = line
    else:
        lines.insert(4, line)
    p = tmp_path / "bad.ply"
    p.write_bytes(("\n".join(lines) + "\nend_header\n").encode() + body)
    _expect(p, "bad PLY header", fragment)


def test_missing_required_properties_are_named(tmp_path):
    props = [p for p in STD if not p.startswith(("f_rest", "n")) and p not in ("opacity", "rot_3")]
    p = tmp_path / "m.ply"
    _write_raw(p, _table(4, props))
    err = _expect(p, "missing required", "opacity", "rot_3")
    assert "rot_2" not in str(err)


def test_non_float_property_is_named_with_its_type(tmp_path):
    props = [p for p in STD if not p.startswith(("f_rest", "n"))]
    p = tmp_path / "t.ply"
    _write_raw(p, _table(4, props, types={"scale_1": "u1"}))
    _expect(p, "'scale_1'", "uchar")


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_value_names_property_and_row(tmp_path, value):
    props = [p for p in STD if not p.startswith(("f_rest", "n"))]
    table = _table(12, props)
    table["y"][7] = value
    p = tmp_path / "nan.ply"
    _write_raw(p, table)
    _expect(p, "'y'", "row 7")


def test_non_finite_extra_is_rejected(tmp_path):
    props = [p for p in STD if not p.startswith("f_rest")]
    table = _table(6, props)
    table["nz"][2] = np.nan
    p = tmp_path / "nan.ply"
    _write_raw(p, table)
    _expect(p, "'nz'", "row 2")


def test_zero_norm_quaternion_names_row(tmp_path):
    props = [p for p in STD if not p.startswith(("f_rest", "n"))]
    table = _table(9, props)
    for k in ("rot_0", "rot_1", "rot_2", "rot_3"):
        table[k][3] = 0.0
    p = tmp_path / "q.ply"
    _write_raw(p, table)
    _expect(p, "zero-norm quaternion", "row 3")


def test_truncated_binary_says_expected_and_got(tmp_path):
    good = _dc_file(tmp_path, n=12)
    data = good.read_bytes()
    p = tmp_path / "short.ply"
    p.write_bytes(data[:-10])
    row = 14 * 4
    _expect(p, "truncated", f"needs {12 * row} bytes", f"got {12 * row - 10}", "11 complete rows")


def test_truncated_ascii_says_expected_and_got_rows(tmp_path):
    props = [p for p in STD if not p.startswith(("f_rest", "n"))]
    p = tmp_path / "a.ply"
    _write_raw(p, _table(8, props), fmt="ascii")
    lines = p.read_bytes().splitlines(keepends=True)
    p.write_bytes(b"".join(lines[:-3]))
    _expect(p, "truncated", "expected 8 vertex rows, got 5")


def test_ascii_row_with_wrong_count(tmp_path):
    props = [p for p in STD if not p.startswith(("f_rest", "n"))]
    p = tmp_path / "a.ply"
    _write_raw(p, _table(4, props), fmt="ascii")
    lines = p.read_bytes().splitlines(keepends=True)
    lines[-2] = b"1 2 3\n"
    p.write_bytes(b"".join(lines))
    _expect(p, "vertex row 2", "expected 14 values, got 3")


def test_no_vertex_element(tmp_path):
    p = tmp_path / "nv.ply"
    p.write_bytes(b"ply\nformat ascii 1.0\nelement point 1\nproperty float x\nend_header\n1\n")
    _expect(p, "no 'vertex' element", "point")


def test_list_element_before_vertex_is_rejected_clearly(tmp_path):
    p = tmp_path / "l.ply"
    _write_raw(p, _table(3), before="element face 1\nproperty list uchar int vertex_indices",
               body_before=b"\x03" + bytes(12))
    _expect(p, "element 'face'", "list", "vertex_indices")


def test_f_rest_gap_and_multiple_of_three(tmp_path):
    props = [p for p in STD if p not in ("f_rest_5",)]
    p = tmp_path / "g.ply"
    _write_raw(p, _table(3, props))
    _expect(p, "f_rest_5")
    props = [p for p in STD if p not in ("f_rest_44",)]
    _write_raw(p, _table(3, props))
    _expect(p, "44 f_rest", "multiple of 3")


def test_missing_file(tmp_path):
    _expect(tmp_path / "nope.ply", "cannot read")


def test_write_rejects_unstorable_extra(tmp_path):
    m = read_ply(_dc_file(tmp_path, n=3))
    bad = SplatMap(means=m.means, quats=m.quats, log_scales=m.log_scales, opacity_logits=m.opacity_logits,
                   sh_dc=m.sh_dc, extra={"c": np.zeros(3, dtype=np.complex64)})
    with pytest.raises(PlyError, match="'c'"):
        write_ply(tmp_path / "o.ply", bad)
    clash = SplatMap(means=m.means, quats=m.quats, log_scales=m.log_scales,
                     opacity_logits=m.opacity_logits, sh_dc=m.sh_dc, extra={"opacity": np.zeros(3, np.float32)})
    with pytest.raises(PlyError, match="'opacity'.*twice"):
        write_ply(tmp_path / "o.ply", clash)
    assert not list(tmp_path.glob(".tmp-*"))  # no temporary file is left behind


# ----------------------------------------------------------------------------------------
# transform and opacity filter on load
# ----------------------------------------------------------------------------------------
def _rotation(axis, angle):
    axis = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


@pytest.fixture
def synthetic(tmp_path):
    p = tmp_path / "s.ply"
    _write_raw(p, _table(200, seed=3))
    return p


def test_scale_on_load(synthetic):
    base = read_ply(synthetic)
    m = read_ply(synthetic, scale=10.0)
    np.testing.assert_allclose(m.means, 10 * base.means.astype(np.float64), rtol=1e-6)
    np.testing.assert_allclose(m.scales, 10 * base.scales, rtol=1e-5)
    np.testing.assert_allclose(m.covariances, 100 * base.covariances, rtol=1e-4, atol=1e-14)


def test_rotation_and_translation_on_load(synthetic):
    base = read_ply(synthetic)
    R = _rotation([1.0, -2.0, 0.5], 0.9)
    t = np.array([1.0, -2.0, 3.0])
    m = read_ply(synthetic, rotation=R, translation=t)
    np.testing.assert_allclose(m.means, base.means.astype(np.float64) @ R.T + t, atol=1e-5)
    # direct computation of R Sigma R^T from the file's own quaternions and scales
    q = base.quats.astype(np.float64)
    Rq = quat_to_rotmat(q / np.linalg.norm(q, axis=1, keepdims=True))
    S = np.exp(base.log_scales.astype(np.float64))
    sigma = np.einsum("nij,nj,nkj->nik", Rq, S ** 2, Rq)
    expect = R @ sigma @ R.T
    np.testing.assert_allclose(m.covariances, expect, rtol=1e-4, atol=1e-6 * np.abs(expect).max())
    nrm = np.stack([base.extra[k] for k in ("nx", "ny", "nz")], axis=1).astype(np.float64) @ R.T
    np.testing.assert_allclose(np.stack([m.extra[k] for k in ("nx", "ny", "nz")], axis=1), nrm, atol=1e-5)
    # the colour and opacity do not move
    assert np.array_equal(m.sh_dc, base.sh_dc) and np.array_equal(m.opacity_logits, base.opacity_logits)


def test_bad_transform_is_rejected(synthetic):
    with pytest.raises(ValueError, match="rotation"):
        read_ply(synthetic, rotation=np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match="scale"):
        read_ply(synthetic, scale=0.0)


def test_opacity_filter_on_load(synthetic):
    base = read_ply(synthetic)
    assert len(read_ply(synthetic, min_opacity=0.0)) == len(base)  # default keeps every splat
    m = read_ply(synthetic, min_opacity=0.5)
    keep = base.opacities >= 0.5
    assert 0 < len(m) == int(keep.sum()) < len(base)
    assert np.array_equal(m.means, base.means[keep])
    assert (m.opacities >= 0.5).all()
    with pytest.raises(ValueError, match="min_opacity"):
        read_ply(synthetic, min_opacity=1.0)


def test_generated_scene_round_trips(tmp_path):
    from shared.maps.scenes import make_scene
    m = make_scene("tiny").map
    out = tmp_path / "tiny.ply"
    write_ply(out, m)
    back = read_ply(out)
    assert back.equals(m)
    write_ply(tmp_path / "again.ply", back)
    assert (tmp_path / "again.ply").read_bytes() == out.read_bytes()


def test_rows_read_in_blocks_equal_the_columns_and_errors_name_late_rows(tmp_path, monkeypatch):
    """The one-pass reader of homogeneous files (blocks of rows, split into columns while in
    cache): the same arrays as the file's columns across block boundaries, and a bad value or
    quaternion in a late block is named by its own row."""
    import shared.maps.ply as ply

    monkeypatch.setattr(ply, "_ROWS_PER_PASS", 7)  # many blocks, and a last short one
    props = STD + ["pos_var"]
    table = _table(53, props, seed=4)
    table["pos_var"] = np.abs(table["pos_var"])
    p = tmp_path / "blocks.ply"
    _write_raw(p, table)
    m = read_ply(p)
    for name, cols in (("means", ["x", "y", "z"]), ("quats", [f"rot_{i}" for i in range(4)]),
                       ("log_scales", ["scale_0", "scale_1", "scale_2"]), ("sh_dc", ["f_dc_0", "f_dc_1", "f_dc_2"]),
                       ("sh_rest", [f"f_rest_{i}" for i in range(45)])):
        np.testing.assert_array_equal(getattr(m, name), np.stack([table[c] for c in cols], axis=1))
    np.testing.assert_array_equal(m.opacity_logits, table["opacity"])
    np.testing.assert_array_equal(m.pos_var, table["pos_var"])
    np.testing.assert_array_equal(m.extra["nx"], table["nx"])
    assert not m.means.flags.writeable and m.sh_rest.flags.c_contiguous
    bad = table.copy()
    bad["f_rest_30"][44] = np.nan
    bad["scale_2"][50] = np.inf  # a later column, in an earlier order: the first column in file order is named
    _write_raw(p, bad)
    _expect(p, "'f_rest_30'", "row 44")
    zero = table.copy()
    for k in ("rot_0", "rot_1", "rot_2", "rot_3"):
        zero[k][36] = 0.0
    _write_raw(p, zero)
    _expect(p, "zero-norm quaternion", "row 36")
    neg = table.copy()
    neg["pos_var"][40] = -1.0
    _write_raw(p, neg)
    _expect(p, "'pos_var'", "row 40")
