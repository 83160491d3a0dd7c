"""A pos_var-only map update keeps the SpatialIndex structure: the fast path equals a
from-scratch build array for array, and the barrier on it equals the brute force."""

from __future__ import annotations

import numpy as np
import pytest

from shared.maps.scenes import make_scene
from shared.safety.barrier import BruteForceBarrier, SafetyBarrier
from shared.safety.spatial_index import _STRUCTURE, SpatialIndex


@pytest.fixture(scope="module")
def trained():  # heavy-tailed sizes, as a trained map
    return make_scene("trained_100k", n_splats=8000).map


def _belief_update(m, rng, frac=0.05, grow=False):
    """A new pos_var: a few splats observed (variance shrinks), some (grow) inflated a lot."""
    pv = np.array(m.pos_var, dtype=np.float64) if m.pos_var is not None else np.full(len(m), 0.02 ** 2)
    idx = rng.choice(len(m), size=max(1, int(frac * len(m))), replace=False)
    pv[idx] *= rng.uniform(0.1, 0.9, len(idx))
    if grow:  # makes s_max cross the factor-2 bins of the splats' sizes
        pv[idx[: len(idx) // 2]] = rng.uniform(0.05, 0.3, len(idx) // 2) ** 2
    return m.with_pos_var(pv.astype(np.float32)), idx


def _assert_same_index(a: SpatialIndex, b: SpatialIndex) -> None:
    for k in (*_STRUCTURE, "var", "cls_smax"):
        x, y = getattr(a, k), getattr(b, k)
        assert x.dtype == y.dtype and np.array_equal(x, y), k
    assert a.s_max == b.s_max and a.n_classes == b.n_classes


@pytest.mark.parametrize("grow", [False, True])
def test_pos_var_update_equals_a_rebuild(trained, grow):
    rng = np.random.default_rng(3)
    m0 = trained.with_pos_var(rng.uniform(0.0, 0.05, len(trained)).astype(np.float32) ** 2)
    ix0 = SpatialIndex(m0)
    m1, changed = _belief_update(m0, rng, grow=grow)
    fast = ix0.updated(m1)
    assert fast.same_geometry(m1) and np.shares_memory(fast.data, ix0.data)  # structure kept, not copied
    assert not np.array_equal(fast.var, ix0.var)
    ref = SpatialIndex(m1)
    _assert_same_index(fast, ref)
    # the old index is untouched (the service may still answer on it)
    _assert_same_index(ix0, SpatialIndex(m0))
    # barrier values: identical to the rebuilt index, and equal to the brute force within the bound
    bf = BruteForceBarrier(m1, 0.9, 50.0, 0.15)
    fb = SafetyBarrier.from_index(fast, 0.9, 50.0, 0.15)
    rb = SafetyBarrier.from_index(ref, 0.9, 50.0, 0.15)
    pts = np.vstack([m1.means[changed[:20]].astype(np.float64) + rng.normal(0, 0.3, (20, 3)),
                     rng.uniform(m1.means.min(axis=0), m1.means.max(axis=0), (20, 3))])
    for p in pts:
        a, r, b = fb.evaluate(p), rb.evaluate(p), bf.evaluate(p)
        assert a.h == r.h and np.array_equal(a.grad, r.grad) and np.array_equal(a.hess, r.hess)
        assert abs(a.h - b.h) <= a.error_bound + 1e-12 * max(1.0, abs(b.h))
        np.testing.assert_allclose(a.grad, b.grad, rtol=1e-6, atol=1e-8)
    np.testing.assert_array_equal(fb.risk_min(pts), rb.risk_min(pts))
    np.testing.assert_allclose(fb.risk_min(pts), bf.risk_min(pts), rtol=0, atol=1e-12)


def test_pos_var_none_and_back(trained):
    ix0 = SpatialIndex(trained)
    assert not ix0.var.any()
    m1 = trained.with_pos_var(np.full(len(trained), 0.01, np.float32))
    _assert_same_index(ix0.updated(m1), SpatialIndex(m1))
    _assert_same_index(ix0.updated(m1).updated(trained), ix0)


def test_geometry_change_rebuilds(trained):
    ix0 = SpatialIndex(trained)
    moved = trained.transformed(translation=np.array([0.5, 0.0, 0.0]))
    assert not ix0.same_geometry(moved)
    ix1 = ix0.updated(moved)
    assert not np.shares_memory(ix1.data, ix0.data)
    _assert_same_index(ix1, SpatialIndex(moved))
    sub = trained.subset(np.arange(len(trained) - 1))  # another size: never the fast path
    assert not ix0.same_geometry(sub)
    with pytest.raises(ValueError, match="pos_var"):
        ix0.with_pos_var(np.zeros(3))


def _mapped(a) -> bool:
    while a is not None:
        if isinstance(a, np.memmap):
            return True
        a = a.base
    return False


def test_shared_index_maps_one_file_per_host(trained, tmp_path):
    from shared.maps.mapfile import derived_path, list_versions, open_mapfile, prune_mapdir, write_mapfile
    from shared.safety.spatial_index import shared_index

    m0 = trained.with_pos_var(np.full(len(trained), 1e-4, np.float32))
    write_mapfile(m0, tmp_path, 1)
    _, mapped = open_mapfile(list_versions(tmp_path)[-1][1])
    a = shared_index(mapped, tmp_path)  # builds and writes the file, then maps it
    files = list(tmp_path.glob("derived-*-barrier_index_v1.spm"))
    assert len(files) == 1
    b = shared_index(mapped, tmp_path)  # another process: maps the same file
    ref = SpatialIndex(m0)
    for ix in (a, b):
        _assert_same_index(ix, ref)
        assert _mapped(ix.data) and _mapped(ix.cell_start) and not ix.data.flags.writeable
    # a new version of the same base: the structure is kept without comparing contents
    m1, _ = _belief_update(m0, np.random.default_rng(5))
    write_mapfile(m1, tmp_path, 2)
    _, same_base = open_mapfile(list_versions(tmp_path)[-1][1])
    assert same_base.means is mapped.means  # this process's open base
    import shared.maps.mapfile as mapfile

    mapfile._bases.clear()  # as if opened anew: other array objects, the same read-only file map
    _, mapped1 = open_mapfile(list_versions(tmp_path)[-1][1])
    assert mapped1.means is not mapped.means and a.same_geometry(mapped1)
    _assert_same_index(a.updated(mapped1), SpatialIndex(m1))
    # a garbled index file is not used: rebuilt
    bad = files[0]
    bad.chmod(0o644)
    raw = bytearray(bad.read_bytes())
    raw[-100] ^= 0xFF
    bad.write_bytes(bytes(raw))
    _assert_same_index(shared_index(mapped, tmp_path), ref)
    # a map in memory, or no directory: built in memory
    assert not _mapped(shared_index(m0, tmp_path).data) and not _mapped(shared_index(mapped, None).data)
    # the derived file goes with its base
    other = trained.transformed(translation=np.array([1.0, 0.0, 0.0]))
    for v in (3, 4):
        write_mapfile(other, tmp_path, v)
    prune_mapdir(tmp_path, keep=2, base_grace_s=0.0)
    assert not derived_path(tmp_path, "0" * 32, "x").exists() and not list(tmp_path.glob("derived-*.spm"))
