"""Eberly point-ellipsoid distance vs an optimisation reference; GroundTruthContact vs brute force."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

from shared.maps.splatmap import SplatMap
from shared.safety.contact import GroundTruthContact
from shared.safety.ellipsoid import eberly_sorted, ellipsoid_distance, sorted_frames, splat_radii


def _random_rotations(n, rng):
    return Rotation.random(n, random_state=rng).as_matrix()


def _surface(c, R, e, u):
    u = u / np.linalg.norm(u)
    return c + R @ (e * u)


def reference_distance(p, c, R, e, rng, starts=8):
    """Signed distance by multistart optimisation over surface points c + R diag(e) u/|u|,
    seeded from a dense spherical sample; sign from the implicit function."""
    # dense sample
    n = 4000
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    pts = c + (v * e) @ R.T
    d2 = ((pts - p) ** 2).sum(1)
    seeds = v[np.argsort(d2)[:starts]]
    best = np.inf
    for u0 in seeds:
        res = minimize(lambda u: float(((_surface(c, R, e, u) - p) ** 2).sum()), u0, method="BFGS",
                       options={"gtol": 1e-14, "maxiter": 2000})
        best = min(best, res.fun, d2.min())
    local = R.T @ (p - c)
    inside = ((local / e) ** 2).sum() < 1.0
    d = np.sqrt(best)
    return -d if inside else d


def _cases(rng):
    cases = []
    for kind in ("generic", "thin", "needle", "sphere", "prolate"):
        for _ in range(6):
            if kind == "generic":
                e = rng.uniform(0.2, 2.0, size=3)
            elif kind == "thin":
                e = np.array([rng.uniform(0.5, 2), rng.uniform(0.5, 2), rng.uniform(1e-4, 1e-2)])
            elif kind == "needle":
                e = np.array([rng.uniform(1, 2), rng.uniform(1e-3, 1e-2), rng.uniform(1e-3, 1e-2)])
            elif kind == "sphere":
                e = np.full(3, rng.uniform(0.3, 1.5))
            else:
                a = rng.uniform(0.3, 1.0)
                e = np.array([a, a, rng.uniform(1.5, 3.0)])
            e = rng.permutation(e)
            R = _random_rotations(1, rng)[0]
            c = rng.normal(size=3)
            for where in ("out", "near", "in"):
                if where == "out":
                    p = c + rng.normal(size=3) * 2.0
                elif where == "near":
                    p = _surface(c, R, e, rng.normal(size=3)) + rng.normal(size=3) * 0.05
                else:
                    p = c + R @ (e * rng.uniform(-0.6, 0.6, size=3))
                cases.append((p, c, R, e))
    return cases


def test_eberly_matches_optimisation_reference():
    rng = np.random.default_rng(0)
    cases = _cases(rng)
    P = np.array([c[0] for c in cases])
    C = np.array([c[1] for c in cases])
    R = np.array([c[2] for c in cases])
    E = np.array([c[3] for c in cases])
    out = ellipsoid_distance(P, C, R, E)
    ref = np.array([reference_distance(*c, rng) for c in cases])
    np.testing.assert_allclose(out.signed, ref, atol=1e-6, rtol=1e-6)
    # the closest point lies on the surface and is at the reported distance
    local = np.einsum("mji,mj->mi", R, out.closest - C)
    np.testing.assert_allclose(((local / E) ** 2).sum(1), 1.0, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(out.closest - P, axis=1), np.abs(out.signed), atol=1e-12)
    # never larger than any sampled surface point (an independent upper bound)
    v = rng.normal(size=(20000, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    for m in range(len(cases)):
        pts = C[m] + (v * E[m]) @ R[m].T
        assert abs(out.signed[m]) <= np.sqrt(((pts - P[m]) ** 2).sum(1).min()) + 1e-12


@pytest.mark.parametrize("y,e,expected", [
    # centre of an ellipsoid: nearest surface point is along the smallest axis
    ([0.0, 0.0, 0.0], [3.0, 2.0, 1.0], -1.0),
    # on the smallest-axis mid-plane, inside, ridge closed form
    ([0.5, 0.3, 0.0], [3.0, 2.0, 1.0], None),
    # on the mid-plane, outside: the 2D ellipse problem
    ([4.0, 1.0, 0.0], [3.0, 2.0, 1.0], None),
    # on two mid-planes, outside along the major axis
    ([5.0, 0.0, 0.0], [3.0, 2.0, 1.0], 2.0),
    # sphere centre
    ([0.0, 0.0, 0.0], [1.5, 1.5, 1.5], -1.5),
    # y0 = 0 with y1, y2 > 0 (bisection with a zero term)
    ([0.0, 2.5, 0.5], [3.0, 2.0, 1.0], None),
    # on the surface
    ([3.0, 0.0, 0.0], [3.0, 2.0, 1.0], 0.0),
    # within float64 of a mid-plane (z2 - 1 rounds to -1): finite, as on it (was x2 = y2 / 0 = inf)
    ([0.5, 0.2, 1e-20], [3.0, 2.0, 1.0], None),
    ([4.0, 1e-19, 1e-20], [3.0, 2.0, 1.0], None),
])
def test_eberly_special_branches(y, e, expected):
    y = np.array([y])
    e = np.array([e])
    x, _, inside, dist = eberly_sorted(y, e)
    sd = -dist[0] if inside[0] else dist[0]
    ref = reference_distance(y[0], np.zeros(3), np.eye(3), e[0], np.random.default_rng(1))
    assert sd == pytest.approx(ref, abs=1e-7)
    if expected is not None:
        assert sd == pytest.approx(expected, abs=1e-12)
    assert ((x[0] / e[0]) ** 2).sum() == pytest.approx(1.0, abs=1e-12)


def test_fixed_iterations_is_coarser_but_converges():
    rng = np.random.default_rng(3)
    n = 200
    R = _random_rotations(n, rng)
    E = rng.uniform(0.05, 1.0, size=(n, 3))
    C = rng.normal(size=(n, 3))
    P = C + rng.normal(size=(n, 3))
    exact = ellipsoid_distance(P, C, R, E).signed
    d25 = ellipsoid_distance(P, C, R, E, n_iter=25).signed
    d200 = ellipsoid_distance(P, C, R, E, n_iter=200).signed
    np.testing.assert_allclose(d200, exact, atol=1e-12)
    assert np.abs(d25 - exact).max() < 1e-2


def test_sorted_frames_reconstruct_world():
    rng = np.random.default_rng(4)
    n = 50
    R = _random_rotations(n, rng)
    E = rng.uniform(0.1, 1.0, size=(n, 3))
    C = rng.normal(size=(n, 3))
    P = rng.normal(size=(n, 3))
    fr = sorted_frames(P, C, R, E)
    np.testing.assert_allclose(C + np.einsum("mij,mj->mi", fr.Q, fr.y), P, atol=1e-12)
    np.testing.assert_allclose(np.einsum("mji,mjk->mik", fr.Q, fr.Q), np.broadcast_to(np.eye(3), (n, 3, 3)), atol=1e-12)
    assert (np.diff(fr.e, axis=1) <= 0).all() and (fr.y >= 0).all()


def test_bad_shapes_are_named():
    with pytest.raises(ValueError, match="rotations"):
        ellipsoid_distance(np.zeros(3), np.zeros((2, 3)), np.zeros((3, 3, 3)), np.ones((2, 3)))
    with pytest.raises(ValueError, match="radii"):
        ellipsoid_distance(np.zeros(3), np.zeros((1, 3)), np.eye(3)[None], -np.ones((1, 3)))
    with pytest.raises(ValueError, match="k_sigma"):
        splat_radii(np.ones((1, 3)), 0.0)


def _random_map(n, rng, extent=3.0):
    means = rng.uniform(-extent, extent, size=(n, 3))
    quats = rng.normal(size=(n, 4))
    # heavy-tailed scales: most small, a few large, some very thin
    scales = np.exp(rng.normal(-3.0, 0.8, size=(n, 3)))
    scales[: n // 50] *= 20.0
    return SplatMap.from_activated(means, quats, scales, np.full(n, 0.5), np.full((n, 3), 0.5))


@pytest.mark.parametrize("k_sigma", [1.0, 2.0])
def test_ground_truth_contact_matches_brute_force(k_sigma):
    rng = np.random.default_rng(5)
    smap = _random_map(3000, rng)
    gt = GroundTruthContact(smap, r_robot=0.15, k_sigma=k_sigma)
    pts = np.concatenate([rng.uniform(-4, 4, size=(60, 3)),  # spread
                          smap.means[:20].astype(np.float64) + rng.normal(size=(20, 3)) * 0.05,  # near/inside
                          np.array([[20.0, 0.0, 0.0]])])  # far away
    fast_c, fast_i = gt.clearance_batch(pts)
    for k, p in enumerate(pts):
        ref_c, ref_i = gt.brute_force_clearance(p)
        assert fast_c[k] == pytest.approx(ref_c, abs=1e-12)
        c1, i1 = gt.clearance(p)
        assert c1 == pytest.approx(ref_c, abs=1e-12)
        assert gt.in_contact(p) == (ref_c < 0)
    assert (fast_c < 0).any() and (fast_c > 0).any()


def test_ground_truth_contact_radius_shifts_clearance():
    rng = np.random.default_rng(6)
    smap = _random_map(500, rng)
    a = GroundTruthContact(smap, r_robot=0.0)
    b = GroundTruthContact(smap, r_robot=0.3)
    pts = rng.uniform(-3, 3, size=(30, 3))
    np.testing.assert_allclose(a.clearance_batch(pts)[0] - 0.3, b.clearance_batch(pts)[0], atol=1e-12)
    with pytest.raises(ValueError, match="r_robot"):
        GroundTruthContact(smap, r_robot=-1.0)


def _reference_clearance(smap, p, r_robot, k_sigma):
    """Every splat, from the map's own float64 geometry (rotations, scales): independent of the
    index and of GroundTruthContact's per-candidate geometry."""
    sd = ellipsoid_distance(p, smap.means.astype(np.float64), smap.rotations, splat_radii(smap.scales, k_sigma)).signed
    return float(sd.min() - r_robot)


@pytest.mark.parametrize("k_sigma", [1.0, 3.0])
def test_ground_truth_contact_matches_independent_reference(k_sigma):
    rng = np.random.default_rng(11)
    smap = _random_map(2000, rng, extent=2.0)
    gt = GroundTruthContact(smap, r_robot=0.1, k_sigma=k_sigma)
    pts = np.concatenate([rng.uniform(-3, 3, size=(40, 3)), smap.means[-10:].astype(np.float64),
                          np.array([[0.0, 0.0, 50.0], [-40.0, 3.0, 0.0]])])  # inside splats and far away
    got, idx = gt.clearance_batch(pts)
    for k, p in enumerate(pts):
        assert got[k] == pytest.approx(_reference_clearance(smap, p, 0.1, k_sigma), abs=1e-12)
        assert gt.signed_distances(p, np.array([idx[k]]))[0] - 0.1 == pytest.approx(got[k], abs=1e-12)


def test_ground_truth_contact_on_a_mapped_map_shares_the_host_index(tmp_path):
    """A map mapped from the host's map dir: the contact's structure is the derived index file
    (the one safety and the planner map), not arrays of its own, and the clearance is exact."""
    import os

    from shared.maps.mapfile import open_mapfile, write_mapfile
    from shared.safety.spatial_index import shared_index

    rng = np.random.default_rng(12)
    smap = _random_map(1500, rng)
    _, mapped = open_mapfile(write_mapfile(smap, tmp_path, 1))
    gt = GroundTruthContact(mapped, r_robot=0.15)
    for a in (gt.index.data, gt.index.order, gt.index.cell_start):
        assert isinstance(a, np.memmap) or isinstance(a.base, np.memmap)
    derived = [p for p in tmp_path.iterdir() if p.name.startswith("derived-") and p.suffix == ".spm"]
    assert len(derived) == 1
    ino = os.stat(derived[0]).st_ino
    assert os.stat(gt.index.data.filename).st_ino == ino
    assert os.stat(shared_index(mapped, tmp_path).data.filename).st_ino == ino  # safety / planner: the same file
    assert isinstance(gt.map.means, np.memmap) or isinstance(gt.map.means.base, np.memmap)
    pts = np.concatenate([rng.uniform(-4, 4, size=(25, 3)), smap.means[:5].astype(np.float64)])
    for p in pts:
        assert gt.clearance(p)[0] == pytest.approx(_reference_clearance(smap, p, 0.15, 1.0), abs=1e-12)


def test_centre_index_within_is_the_brute_force_predicate():
    from shared.safety.contact import CentreIndex

    rng = np.random.default_rng(13)
    smap = _random_map(4000, rng)
    ix = CentreIndex(smap)
    mu = smap.means.astype(np.float64)
    for p, r in [(rng.uniform(-3, 3, 3), 0.7), (np.zeros(3), 0.0), (np.array([9.0, 0, 0]), 1.0),
                 (rng.uniform(-3, 3, 3), 10.0), (mu[7], 0.3)]:
        ref = np.flatnonzero(((mu - p) ** 2).sum(1) <= r * r)
        np.testing.assert_array_equal(ix.within(p, r), ref)


def test_a_point_within_float64_of_a_mid_plane_is_not_dropped() -> None:
    """The kernel and the numpy path give the mid-plane's distance, not inf (which would drop the
    splat out of a clearance's minimum)."""
    from shared.safety.ellipsoid import _signed_distance_one

    e = np.array([3.0, 2.0, 1.0])
    for y in ([0.5, 0.2, 1e-20], [4.0, 1e-19, 1e-20]):
        _, _, inside, dist = eberly_sorted(np.array([y]), e[None])
        on = eberly_sorted(np.array([[y[0], y[1], 0.0]]), e[None])[3]
        assert np.isfinite(dist[0]) and dist[0] == pytest.approx(on[0], abs=1e-12)
        sd = _signed_distance_one(*y, np.zeros(3, np.float32), np.array([1, 0, 0, 0], np.float32),
                                  np.log(e).astype(np.float32), 1.0)
        assert sd == pytest.approx(-dist[0] if inside[0] else dist[0], abs=1e-6)  # (float32 log-scales)


@pytest.mark.parametrize("k_sigma", [1.0, 2.5])
def test_compiled_clearance_matches_the_numpy_path(k_sigma):
    """GroundTruthContact._clearance_one (one numba call, no GIL) against the vectorised numpy path
    it replaced, on spread points, points near and inside splats, at splat centres (y = 0: Eberly's
    y2 == 0 branches) and on a splat's principal planes."""
    rng = np.random.default_rng(21)
    smap = _random_map(2500, rng, extent=2.0)
    gt = GroundTruthContact(smap, r_robot=0.1, k_sigma=k_sigma)
    centres = smap.means[:15].astype(np.float64)
    on_axis = centres[:10] + smap.rotations[:10, :, 0] * 0.01  # along a principal axis: y1 = y2 = 0
    pts = np.concatenate([rng.uniform(-3, 3, size=(80, 3)), centres, on_axis,
                          centres + rng.normal(size=(15, 3)) * 0.02, np.array([[30.0, -2.0, 1.0]])])
    for p in pts:
        c_fast, i_fast = gt._clearance_one(p)
        c_ref, i_ref = gt._clearance_one_numpy(p)
        assert c_fast == pytest.approx(c_ref, abs=1e-12), p
        assert gt.signed_distances(p, np.array([i_fast]))[0] == pytest.approx(c_fast, abs=1e-12)
