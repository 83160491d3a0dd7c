"""EIG, prior, risk mask, directions, NBV and the proxy backend."""

import math

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from shared.maps.splatmap import SplatMap
from shared.perception.eig import (
    FisherPrior,
    ProxyEIG,
    ViewModel,
    candidate_poses,
    compare_backends,
    default_lambdas,
    info_directions,
    make_field,
    mask_radii,
    next_best_view,
    risk_mask,
)

VIEW = ViewModel(width=24, height=18, fov_x_deg=60.0, far=10.0)


def cluster(centre, n, rng, spread=0.25):
    return np.asarray(centre) + rng.normal(0, spread, (n, 3))


def two_cluster_map(seed=0, n=40) -> SplatMap:
    """Cluster A at left-front (+y, partly outside the 60 deg view), cluster B at right-front (-y),
    robot at the origin facing +x."""
    rng = np.random.default_rng(seed)
    means = np.vstack([cluster([3.0, 2.0, 0.5], n, rng), cluster([3.0, -1.2, 0.5], n, rng)])
    N = len(means)
    return SplatMap.from_activated(means, rng.normal(size=(N, 4)), rng.uniform(0.05, 0.15, (N, 3)),
                                   rng.uniform(0.5, 0.95, N), rng.uniform(0.1, 0.9, (N, 3)),
                                   pos_var=np.r_[np.full(n, 0.04), np.full(n, 1e-4)].astype(np.float32))


def test_lambdas_are_scale_aware():
    lam = default_lambdas()
    assert lam["means"] == pytest.approx(1.0) and lam["color"] == pytest.approx(2.5e-3)
    # prior std in cm instead of m: lambda scales like F does, by (1/100)^2
    assert default_lambdas(sigma0={"means": 5.0})["means"] == pytest.approx(1e-4)


def test_eig_drops_after_view_is_added():
    m = two_cluster_map()
    prior = FisherPrior(m, view=VIEW, dtype=torch.float64)
    cam = VIEW.camera([0, 0, 0.5], 0.0)
    other = VIEW.camera([0, 0, 0.5], -0.5)
    e0, e_other0 = prior.eig(cam), prior.eig(other)
    assert e0 > 0
    prior.add_view(cam)
    e1 = prior.eig(cam)
    assert e1 < 0.5 * e0
    assert prior.eig(other) < e_other0  # the views overlap: the other loses some gain too
    prior.add_view(cam)
    assert prior.eig(cam) < e1
    # a mask restricts the sum to its splats
    mask = np.zeros(len(m), bool)
    mask[:40] = True
    assert prior.eig(cam, mask) + prior.eig(cam, ~mask) == pytest.approx(prior.eig(cam), rel=1e-12)


def test_a_prior_without_its_tensors_is_the_same_field():
    """keep_splats=False (the eig service's crops): the numba constants alone give the same EIG and
    H; the tensors are gone (a clear error), and the torch engine refuses it."""
    m = two_cluster_map()
    full, lean = FisherPrior(m, view=VIEW), FisherPrior(m, view=VIEW, keep_splats=False)
    assert lean.n == full.n == len(m)
    cam, other = VIEW.camera([0, 0, 0.5], 0.0), VIEW.camera([0, 0, 0.5], -0.5)
    for p in (full, lean):
        p.add_view(cam)
    assert torch.equal(full.H, lean.H) and full.eig(other) == lean.eig(other)
    with pytest.raises(RuntimeError, match="keep_splats=False"):
        _ = lean.splats
    with pytest.raises(ValueError, match="numba"):
        FisherPrior(m, view=VIEW, engine="torch", keep_splats=False)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_risk_mask_is_exact(seed):
    rng = np.random.default_rng(seed)
    means = rng.uniform(-5, 5, (5000, 3))
    wps = rng.uniform(-4, 4, (12, 3))
    r_min = rng.uniform(0.0, 2.0, 12)
    beta1, beta2 = 1.5, 0.8
    got = risk_mask(means, wps, r_min, beta1, beta2)
    r = beta1 * np.exp(-beta2 * r_min)
    d2 = ((means[:, None, :] - wps[None]) ** 2).sum(-1)
    want = (d2 <= r[None] ** 2).any(1)
    assert np.array_equal(got, want) and 0 < want.sum() < len(means)
    assert np.array_equal(risk_mask(means, wps, r_min, beta1, beta2, tree=cKDTree(means)), want)
    np.testing.assert_allclose(mask_radii(r_min, beta1, beta2), r)
    # exact on the boundary: a splat placed at exactly r from a waypoint is in
    # on the boundary (r = 1 exactly): in; just outside: out
    pts = np.array([[1.0, 0, 0], [0, 0, 1.0 + 1e-12]])
    assert risk_mask(pts, np.zeros((1, 3)), [0.0], 1.0, 3.0).tolist() == [True, False]


def test_directions_point_to_the_unseen_cluster():
    m = two_cluster_map()
    prior = FisherPrior(m, view=VIEW, dtype=torch.float64)
    p0 = np.array([0.0, 0.0, 0.5])
    # cluster B (-y) has been seen from many nearby views; cluster A (+y) never
    for a in np.linspace(-0.9, 0.0, 5):
        for dy in (-0.3, 0.0):
            prior.add_view(VIEW.camera(p0 + [0, dy, 0], a), mask=np.arange(40, 80))
    d = info_directions(prior, p0, 0.0)
    assert d.n_masked == len(m) and d.eig > 0 and d.grad_norm > 0
    assert np.isclose(np.linalg.norm(d.d_pi), 1.0) and d.d_pi[2] == 0.0
    assert d.d_pi[1] > 0.3  # towards +y, the unseen cluster
    assert d.d_eta[1] > 0.0 and d.dI_dtheta > 0  # turn left
    eta = np.array([1.0, 0, 0])
    assert abs(d.h_eta(eta)) > 1e-3  # not identically zero
    assert set(d.timings) >= {"culling", "pairs", "compositing", "fisher", "differences", "total"}
    dg = info_directions(prior, p0, 0.0, heading_mode="gradient", heading_step=0.3)
    assert dg.d_eta[1] > 0 and dg.h_eta(eta) == pytest.approx(math.cos(0.3))
    # mirror: heading already at the best sampled heading keeps it (h_eta = 1)
    best = info_directions(prior, p0, math.atan2(d.d_eta[1], d.d_eta[0]), heading_offsets=(-0.3, 0.3))
    assert best.h_eta(best.d_eta) == pytest.approx(1.0)


def test_proxy_backend_and_rank_correlation():
    m = two_cluster_map()
    proxy = make_field("proxy", m)
    assert isinstance(proxy, ProxyEIG)
    np.testing.assert_allclose(proxy.sigma, np.sqrt(m.pos_var.astype(np.float64)))
    d = info_directions(proxy, [1.5, 0.8, 0.5], 0.0, step_pos=0.05, step_yaw=0.01)
    assert d.backend == "proxy" and d.d_pi[1] > 0 and d.d_eta[1] > 0  # A has the larger sigma
    # the proxy by hand for one pose
    p, th = np.array([0.5, 0.2, 0.5]), 0.3
    diff = m.means.astype(np.float64) - p
    dist = np.linalg.norm(diff, axis=1)
    ang = np.abs((np.arctan2(diff[:, 1], diff[:, 0]) - th + np.pi) % (2 * np.pi) - np.pi)
    want = (np.exp(-2 * dist) * proxy.sigma / (1 + np.exp(-30 * (math.radians(20) - ang))))[dist <= 2.5].sum()
    assert proxy.eig_many(p[None], [th])[0] == pytest.approx(want, rel=1e-12)
    # Fisher EIG with a prior that mirrors the proxy's sigma: cluster B well known
    prior = FisherPrior(m, view=VIEW, dtype=torch.float64)
    for a in (-0.6, -0.3, 0.0):
        prior.add_view(VIEW.camera([0, 0, 0.5], a), mask=np.arange(40, 80))
    P, Y = candidate_poses([0, 0, 0.5], 0.0, radius=0.5, n_positions=4, n_headings=6)
    rho, pval, ef, ep = compare_backends(prior, proxy, P, Y)
    assert ef.shape == ep.shape == (len(P),) and -1 <= rho <= 1
    assert rho > 0.0  # they agree on the ordering, loosely (the value is reported in docs)


def test_next_best_view_is_the_best_candidate():
    m = two_cluster_map()
    prior = FisherPrior(m, view=VIEW, dtype=torch.float64)
    nbv = next_best_view(prior, [0, 0, 0.5], 0.0, radius=0.5, n_positions=3, n_headings=4)
    assert len(nbv.eigs) == 4 * 4 and nbv.eig == pytest.approx(nbv.eigs.max())
    assert nbv.eig >= nbv.eigs[0]  # at least as good as staying
    assert np.allclose(nbv.positions[:, 2], 0.5)
    cam = VIEW.camera(nbv.position, nbv.yaw)
    assert prior.eig(cam) == pytest.approx(nbv.eig, rel=1e-9)
    assert np.cos(nbv.yaw) > 0  # facing the clusters, not away
