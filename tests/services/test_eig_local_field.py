"""The eig service's map holding: LocalFisherField (a crop near the cameras) against FisherPrior on
the whole map, the service's risk mask against the brute-force predicate, and a mapped map's
index structure shared with the host (no KD-tree or float64 copy of its own)."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest

from services.eig.local_field import LocalFisherField, render_bound
from services.eig.service import EigConfig, _Current
from shared.maps.splatmap import SplatMap
from shared.perception.eig import FisherPrior, ViewModel, risk_mask

VIEW = ViewModel(width=32, height=24, far=3.0)  # a short far plane: crops matter on a small map


def _corridor(n: int, seed: int = 0) -> SplatMap:
    """Splats along a 24 m corridor (walls, floor, clutter), the robot flies down its middle."""
    rng = np.random.default_rng(seed)
    means = np.c_[rng.uniform(-12, 12, n), rng.uniform(-2.0, 2.0, n), rng.uniform(0.0, 2.0, n)]
    clear = (np.abs(means[:, 1]) < 0.6) & (np.abs(means[:, 2] - 1.0) < 0.6)
    means[clear, 1] += np.sign(means[clear, 1] + 1e-9) * 1.2  # an open tube along x at y = 0, z = 1
    scales = np.exp(rng.normal(-2.8, 0.5, (n, 3)))
    scales[: n // 100] *= 8.0  # a few large splats (they reach farther on screen)
    return SplatMap.from_activated(means, rng.normal(size=(n, 4)), scales, rng.uniform(0.2, 0.95, n),
                                   rng.uniform(0, 1, (n, 3)))


def _poses(k: int) -> list[tuple[np.ndarray, float]]:
    xs = np.linspace(-10.0, 10.0, k)
    return [(np.array([x, 0.05 * math.sin(x), 1.0]), 0.7 * math.sin(0.9 * x)) for x in xs]


def test_render_bound_holds_every_rendered_splat():
    m = _corridor(6000, seed=1)
    full = FisherPrior(m, view=VIEW)
    smax = m.scales.max(axis=1)
    for p, yaw in _poses(7):
        cam = VIEW.camera(p, yaw)
        F = full.fisher([cam], np.arange(len(m)), restrict=False)[0].numpy()
        seen = np.flatnonzero(np.abs(F).sum(axis=1) > 0)
        assert len(seen) > 50
        r0, k = render_bound(cam)
        d = np.linalg.norm(m.means[seen].astype(np.float64) - p, axis=1)
        assert (d <= r0 + k * smax[seen]).all()
        assert r0 < 1.5 * VIEW.far  # and the bound is not vacuous


def test_local_field_equals_fisher_prior_on_the_whole_map():
    m = _corridor(30000)
    full = FisherPrior(m, view=VIEW)
    local = LocalFisherField(m, view=VIEW, reach_m=1.0)
    assert local.n == len(m) and isinstance(local, FisherPrior)
    rng = np.random.default_rng(3)
    for j, (p, yaw) in enumerate(_poses(16)):
        cam = VIEW.camera(p, yaw)
        full.add_view(cam)
        local.add_view(cam)
        if j % 3 == 0:  # EIG of a batch of nearby poses (as info_directions / next_best_view ask)
            P = p + np.c_[rng.uniform(-0.4, 0.4, (6, 2)), np.zeros(6)]
            Y = yaw + rng.uniform(-1.2, 1.2, 6)
            mask = np.linalg.norm(m.means.astype(np.float64) - p, axis=1) < 2.0
            mask[rng.integers(0, len(m), 200)] = True  # masked splats far away add nothing
            np.testing.assert_allclose(local.eig_many(P, Y, mask), full.eig_many(P, Y, mask), rtol=1e-9, atol=1e-12)
            ids = np.flatnonzero(mask)
            np.testing.assert_allclose(local.fisher([VIEW.camera(P[0], Y[0])], ids).numpy(),
                                       full.fisher([VIEW.camera(P[0], Y[0])], ids).numpy(), rtol=1e-9, atol=1e-15)
    H = full.H.numpy()
    np.testing.assert_allclose(local.prior(np.arange(len(m))), H, rtol=1e-9, atol=1e-15)
    assert (H != 0).any(axis=1).sum() > 1000  # the views saw many splats, most of them outside the last crop
    assert local.crops_cut > 5 and local.n_held < len(m) // 2 and local.n_views == full.n_views == 16
    # one call whose cameras are far apart: the crop widens for it, still exact
    P = np.array([[-9.0, 0.0, 1.0], [9.0, 0.0, 1.0]])
    np.testing.assert_allclose(local.eig_many(P, [0.0, math.pi], None), full.eig_many(P, [0.0, math.pi], None),
                               rtol=1e-9)


def test_service_risk_mask_is_the_brute_force_predicate():
    m = _corridor(20000, seed=2)
    cur = _Current(1, m, EigConfig(model="unicycle"), VIEW, [], 0)
    rng = np.random.default_rng(4)
    for _ in range(5):
        wps = np.linspace([-8.0, 0, 1], [-8.0 + rng.uniform(0, 6), rng.uniform(-1, 1), 1.0], 10)
        r_min = rng.uniform(-0.1, 0.8, 10)
        np.testing.assert_array_equal(cur.risk_mask(wps, r_min, 1.5, 2.0), risk_mask(m.means, wps, r_min, 1.5, 2.0))
    with pytest.raises(ValueError, match="r_min"):
        cur.risk_mask(wps, r_min[:3], 1.5, 2.0)


def test_mapped_map_is_held_without_a_copy(tmp_path):
    """A map mapped from the host's map dir: the eig's mask lookup is the derived index file the
    safety service and the planner map (same inode), the map's columns stay memory maps, and
    the field holds a crop, not the whole map."""
    from shared.maps.mapfile import open_mapfile, write_mapfile
    from shared.safety.spatial_index import shared_index

    m = _corridor(20000, seed=5)
    _, mapped = open_mapfile(write_mapfile(m, tmp_path, 1))
    cfg = EigConfig(model="unicycle")
    cur = _Current(1, mapped, cfg, VIEW, [(np.array([-9.0, 0.0, 1.0]), 0.0)], 1)
    ino = os.stat(shared_index(mapped, tmp_path).data.filename).st_ino
    assert os.stat(cur.index.data.filename).st_ino == ino
    assert all(isinstance(getattr(cur.map, a), np.memmap) or isinstance(getattr(cur.map, a).base, np.memmap)
               for a in ("means", "quats", "log_scales", "sh_dc"))
    assert 0 < cur.field.n_held < len(m) // 2
    # a pos_var-only version keeps the index and the field (same mapped base: no comparison pass)
    fused = mapped.with_pos_var(np.full(len(m), 0.01, np.float32))
    nxt = _Current(2, fused, cfg, VIEW, [], 1, previous=cur)
    assert nxt.index is cur.index and nxt.field is cur.field and not nxt.rebuilt
