"""SpatialIndex's numba build (counting sort, one pass for the rows) against the numpy build it
replaced (argsort per class, map_covariance_upper): the same structure array for array, the same
means, the same s_geo / kappa inputs bitwise, and Sigma's entries within a few ulps of s_geo^2."""

from __future__ import annotations

import math

import numpy as np
import pytest

from shared.maps.scenes import make_scene
from shared.maps.splatmap import SplatMap
from shared.safety.risk import map_covariance_upper
from shared.safety.spatial_index import CLASS_FACTOR, SpatialIndex

_MAX_CELLS_PER_SPLAT = 8


def reference_build(splat_map: SplatMap, cell_size: float | None = None,
                    class_factor: float = CLASS_FACTOR) -> dict[str, np.ndarray]:
    """The numpy build (as it was before the numba one): classes by s_geo, per class a grid and a
    stable argsort of the flat cells."""
    means = splat_map.means.astype(np.float64)
    cov6 = map_covariance_upper(splat_map.quats, splat_map.log_scales)
    s_geo = np.exp(splat_map.log_scales.max(axis=1).astype(np.float64))
    s0 = max(float(s_geo.min()), 1e-9)
    cls = np.floor(np.log(np.maximum(s_geo, s0) / s0) / math.log(class_factor) + 1e-12).astype(np.int64)
    los, cells, dims, offs, counts, orders = [], [], [], [], [], []
    total = 0
    for j, k in enumerate(np.unique(cls)):
        sel = np.flatnonzero(cls == k)
        m = means[sel]
        lo, hi = m.min(axis=0), m.max(axis=0)
        ext = np.maximum(hi - lo, 1e-6)
        smk = float(s_geo[sel].max())
        if j == 0 and cell_size is not None:
            h = float(cell_size)
        else:
            spacing = (np.prod(np.maximum(ext, 2.0 * smk)) / len(sel)) ** (1.0 / 3.0)
            h = max(2.0 * smk, spacing, float(ext.max()) / 1024.0)
        while True:
            d = np.maximum(np.ceil(ext / h).astype(np.int64) + 1, 1)
            if np.prod(d) <= _MAX_CELLS_PER_SPLAT * len(sel) + 64:
                break
            h *= 1.25
        ijk = np.clip(((m - lo) / h).astype(np.int64), 0, d - 1)
        flat = (ijk[:, 0] * d[1] + ijk[:, 1]) * d[2] + ijk[:, 2]
        los.append(lo - 1e-9)
        cells.append(h)
        dims.append(d)
        offs.append(total + len(offs))
        counts.append(np.bincount(flat, minlength=int(np.prod(d))))
        orders.append(sel[np.argsort(flat, kind="stable")])
        total += int(np.prod(d))
    perm = np.concatenate(orders)
    cs, row0 = [], 0
    for cnt in counts:
        cs.append(row0 + np.concatenate([[0], np.cumsum(cnt)]))
        row0 += int(cnt.sum())
    return {"cell_start": np.concatenate(cs).astype(np.int64), "means": means[perm], "cov6": cov6[perm],
            "order": perm, "s_geo_rows": s_geo[perm], "cls_lo": np.array(los).reshape(-1, 3),
            "cls_cell": np.array(cells), "cls_dims": np.array(dims, dtype=np.int64).reshape(-1, 3),
            "cls_off": np.array(offs, dtype=np.int64), "cls_count": np.array([len(o) for o in orders]),
            "lo_all": means.min(axis=0), "hi_all": means.max(axis=0)}


def _maps() -> list[tuple[str, SplatMap, float | None]]:
    big = make_scene("trained_100k", n_splats=30_000).map
    rng = np.random.default_rng(3)
    n = 500
    one_size = SplatMap(means=rng.uniform(-2, 2, (n, 3)).astype(np.float32),
                        quats=rng.normal(size=(n, 4)).astype(np.float32) * 3.0,  # (not unit, as trained)
                        log_scales=np.full((n, 3), math.log(0.05), np.float32),
                        opacity_logits=np.zeros(n, np.float32), sh_dc=np.zeros((n, 3), np.float32))
    single = SplatMap(means=np.array([[1.0, -2.0, 0.5]], np.float32), quats=np.array([[1.0, 0, 0, 0]], np.float32),
                      log_scales=np.log(np.array([[0.1, 0.02, 0.3]], np.float32)),
                      opacity_logits=np.zeros(1, np.float32), sh_dc=np.zeros((1, 3), np.float32))
    return [("trained_30k", big.with_pos_var(rng.uniform(0, 0.01, len(big)).astype(np.float32)), None),
            ("trained_30k_cell", big, 0.07), ("stonehenge", make_scene("stonehenge").map, None),
            ("one_size", one_size, None), ("single", single, None)]


@pytest.mark.parametrize("name,splat_map,cell", _maps(), ids=lambda v: v if isinstance(v, str) else "")
def test_build_matches_the_numpy_build(name: str, splat_map: SplatMap, cell: float | None) -> None:
    ix = SpatialIndex(splat_map, cell_size=cell)
    ref = reference_build(splat_map, cell_size=cell)
    for k in ("cell_start", "order", "s_geo_rows", "cls_lo", "cls_cell", "cls_dims", "cls_off", "cls_count",
              "lo_all", "hi_all"):
        got, want = np.asarray(getattr(ix, k)), ref[k]
        assert got.dtype == want.dtype, (name, k)
        assert np.array_equal(got, want), (name, k)
    assert np.array_equal(ix.data[:, :3], ref["means"])
    # Sigma: plain sums of three products against numpy's batched matmul (its own rounding)
    err = np.abs(ix.data[:, 3:] - ref["cov6"]).max(axis=1)
    assert np.all(err <= 8 * np.finfo(np.float64).eps * ix.s_geo_rows ** 2), name
    # the variance part (kappa_k's s_max per class) follows from the same arrays: the same numbers
    pv = np.zeros(len(splat_map)) if splat_map.pos_var is None else splat_map.pos_var.astype(np.float64)
    s_rows = np.sqrt(ref["s_geo_rows"] ** 2 + pv[ref["order"]])
    starts = np.concatenate([[0], np.cumsum(ref["cls_count"])[:-1]])
    assert np.array_equal(ix.cls_smax, np.maximum.reduceat(s_rows, starts))


def test_with_pos_var_rejects_bad_variances_and_changes_nothing() -> None:
    m = make_scene("trained_100k", n_splats=3000).map
    ix = SpatialIndex(m)
    var, smax = ix.var.copy(), ix.cls_smax.copy()
    for bad in (np.nan, -1e-6, np.inf):
        pv = np.full(len(m), 1e-4)
        pv[17] = bad
        with pytest.raises(ValueError, match="pos_var: expected finite values >= 0.*at splat 17"):
            ix.with_pos_var(pv)
    assert np.array_equal(ix.var, var) and np.array_equal(ix.cls_smax, smax)
    pv = np.linspace(0.0, 1e-3, len(m))
    ix1 = ix.with_pos_var(pv.astype(np.float32))
    assert np.array_equal(ix1.var, pv.astype(np.float32).astype(np.float64)[ix.order])
    assert ix1.s_lo == math.sqrt(ix.s_min_geo ** 2 + 0.0)
