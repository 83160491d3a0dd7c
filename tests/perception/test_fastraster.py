"""The fused numba fast path (shared.perception.fastraster) against the torch rasteriser (float64).

`shared.perception.render.rasterize` is itself held against the per-pixel reference and against
autograd Jacobians (tests/perception/test_render.py, tests/perception/test_fisher.py); here the numba kernels are
held against it: images, Fisher, the analytic projection Jacobian, and FisherPrior / the
directions on both engines.
"""

import dataclasses
import math

import numpy as np
import pytest
import torch

from shared.maps.splatmap import SplatMap
from shared.perception.camera import Camera
from shared.perception.eig import FisherPrior, ViewModel, info_directions
from shared.perception.fastraster import FastSplats, _intrinsics, rasterize_fast
from shared.perception.fisher_kernels import _proj_jac
from shared.perception.render import SplatTensors, _camera_tensors, _project_jac, rasterize
from shared.perception.render_reference import render_reference

BG = (0.2, 0.3, 0.4)


def random_map(seed: int, n: int = 40) -> SplatMap:
    """Random splats in front of the origin; every other seed has some colours outside [0, 1]
    (clipped: zero colour derivative)."""
    rng = np.random.default_rng(seed)
    means = np.c_[rng.uniform(1.5, 4, n), rng.uniform(-1, 1, n), rng.uniform(-0.7, 0.7, n)]
    m = SplatMap.from_activated(means, rng.normal(size=(n, 4)), rng.uniform(0.05, 0.4, (n, 3)),
                                rng.uniform(0.3, 0.999, n), rng.uniform(0.05, 0.95, (n, 3)))
    if seed % 2:
        m = dataclasses.replace(m, sh_dc=(m.sh_dc * 2.5).astype(np.float32))
    return m


def cams_for(seed: int, k: int = 3, w: int = 16, h: int = 12):
    return [Camera.looking([0, 0.05 * j, 0.02 * j], 0.1 * seed + 0.07 * j, width=w, height=h) for j in range(k)]


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
@pytest.mark.parametrize("restrict", [False, True])
@pytest.mark.parametrize("replay", [True, False])
def test_fast_matches_torch_images_and_fisher(seed, restrict, replay):
    # replay: the Fisher summed from the pairs the compositing recorded; False: the second pass
    S = SplatTensors.from_map(random_map(seed))
    cams = cams_for(seed)
    ids = np.arange(seed % 3, S.n, 3)
    a = rasterize(cams, S, bg=BG, fisher_ids=ids, depth_weight=0.25, restrict=restrict)
    b = rasterize_fast(cams, S, bg=BG, fisher_ids=ids, depth_weight=0.25, restrict=restrict, replay=replay)
    assert a.n_visible == b.n_visible and a.restricted == b.restricted == restrict
    assert float(a.alpha.max()) > 0.9 and float(a.fisher.abs().max()) > 0  # non-trivial, partly saturated
    for name in ("rgb", "depth_sum", "alpha", "depth"):
        torch.testing.assert_close(getattr(b, name), getattr(a, name), rtol=0, atol=1e-11, msg=name)
    scale = a.fisher.abs().amax((0, 1))  # per column
    err = ((b.fisher - a.fisher).abs() / (a.fisher.abs() + 1e-12 * scale)).max()
    assert float(err) < 1e-9, f"max relative Fisher error {float(err):.3e}"


def test_fast_images_match_reference_without_fisher():
    m = random_map(5, n=30)
    S = SplatTensors.from_map(m)
    cam = Camera.looking([0, 0, 0], 0.2, width=12, height=10)
    r = rasterize_fast([cam], S, bg=BG)
    rgb, dsum, acc = render_reference(cam, S.means, S.quats, S.log_scales, S.opacity_logits, S.sh_dc, bg=BG)
    assert r.fisher is None and not r.restricted
    torch.testing.assert_close(r.rgb[0], rgb, rtol=0, atol=1e-11)
    torch.testing.assert_close(r.depth_sum[0], dsum, rtol=0, atol=1e-11)
    torch.testing.assert_close(r.alpha[0], acc, rtol=0, atol=1e-11)


def test_stop_rule_and_alpha_cap_match():
    """Dense opaque stack: many pixels stop (T < 1e-4) and alphas hit the 0.99 cap."""
    rng = np.random.default_rng(7)
    n = 60
    means = np.c_[rng.uniform(1.0, 1.5, n), rng.uniform(-0.2, 0.2, n), rng.uniform(-0.2, 0.2, n)]
    m = SplatMap.from_activated(means, rng.normal(size=(n, 4)), rng.uniform(0.3, 0.6, (n, 3)),
                                np.full(n, 0.9999), rng.uniform(0.1, 0.9, (n, 3)))
    S = SplatTensors.from_map(m)
    cam = Camera.looking([0, 0, 0], 0.0, width=12, height=10)
    ids = np.arange(n)
    a = rasterize([cam], S, bg=BG, fisher_ids=ids, depth_weight=0.25, keep_pairs=True)
    b = rasterize_fast([cam], S, bg=BG, fisher_ids=ids, depth_weight=0.25)
    assert bool(a.pairs.clamped.any()) and float(a.alpha.min()) > 0.99  # capped alphas; every pixel saturates (stops)
    torch.testing.assert_close(b.rgb, a.rgb, rtol=0, atol=1e-11)
    scale = a.fisher.abs().amax((0, 1))
    assert float(((b.fisher - a.fisher).abs() / (a.fisher.abs() + 1e-12 * scale)).max()) < 1e-9


@pytest.mark.parametrize("yaw", [0.0, 0.6])  # 0.6: some splats beyond the 1.3 tan(fov/2) clamp
def test_projection_jacobian_matches_jvp(yaw):
    S = SplatTensors.from_map(random_map(4, n=25))
    cam = Camera.looking([0.1, -0.2, 0.05], yaw, width=16, height=12)
    fs = FastSplats.from_splats(S)
    pos, R, intr, _ = _camera_tensors([cam], torch.float64, "cpu")
    M = S.n
    theta = torch.cat([S.means, S.log_scales], 1)
    Jt = _project_jac(theta, S.quats, pos.expand(M, 3), R.expand(M, 3, 3), intr.expand(M, 6))[:, :6, :]
    J = np.zeros((6, 6))
    rx = ((S.means.numpy() - cam.position) @ cam.rotation)
    clamped = np.abs(rx[:, 0] / rx[:, 2]) > 1.3 * cam.tan_half_fov[0]
    assert yaw == 0.0 or clamped.any()
    for i in range(M):
        _proj_jac(fs.means[i], fs.rs[i], cam.position, cam.rotation, _intrinsics(cam), J)
        np.testing.assert_allclose(J, Jt[i].numpy(), rtol=1e-10, atol=1e-10 * float(Jt[i].abs().max()))


def test_fisher_prior_engines_agree():
    rng = np.random.default_rng(0)
    n = 80
    means = np.vstack([np.array([3.0, 2.0, 0.5]) + rng.normal(0, 0.25, (n // 2, 3)),
                       np.array([3.0, -1.2, 0.5]) + rng.normal(0, 0.25, (n // 2, 3))])
    m = SplatMap.from_activated(means, rng.normal(size=(n, 4)), rng.uniform(0.05, 0.15, (n, 3)),
                                rng.uniform(0.5, 0.95, n), rng.uniform(0.1, 0.9, (n, 3)))
    view = ViewModel(width=24, height=18)
    pn = FisherPrior(m, view=view, dtype=torch.float64, engine="numba")
    pt = FisherPrior(m, view=view, dtype=torch.float64, engine="torch")
    for p in (pn, pt):
        p.add_view(view.camera([0, 0, 0.5], -0.4))
    torch.testing.assert_close(pn.H, pt.H, rtol=1e-9, atol=1e-12 * float(pt.H.abs().max()))
    mask = np.zeros(n, bool)
    mask[::2] = True
    dn, dt = info_directions(pn, [0, 0, 0.5], 0.0, mask), info_directions(pt, [0, 0, 0.5], 0.0, mask)
    assert dn.eig == pytest.approx(dt.eig, rel=1e-9) and dn.eig > 0
    np.testing.assert_allclose(dn.d_pi, dt.d_pi, atol=1e-8)
    np.testing.assert_array_equal(dn.d_eta, dt.d_eta)
    assert set(dn.timings) >= {"culling", "pairs", "compositing", "fisher", "differences", "total"}
    with pytest.raises(ValueError, match="engine"):
        FisherPrior(m, engine="cuda")
    assert math.isfinite(dn.grad_norm)


def test_replay_equals_second_pass_and_falls_back_when_the_record_would_not_fit(monkeypatch):
    S = SplatTensors.from_map(random_map(5))
    cams = cams_for(5, k=4, w=32, h=24)
    ids = np.arange(0, S.n, 2)
    a = rasterize_fast(cams, S, bg=BG, fisher_ids=ids, depth_weight=0.25, restrict=True, replay=False)
    b = rasterize_fast(cams, S, bg=BG, fisher_ids=ids, depth_weight=0.25, restrict=True, replay=True)
    assert float(a.fisher.abs().max()) > 0
    torch.testing.assert_close(b.fisher, a.fisher, rtol=1e-12, atol=0)
    for name in ("rgb", "depth_sum", "alpha"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    import shared.perception.fastraster as fr
    monkeypatch.setattr(fr, "MAX_RECORDED_PAIRS", 0)  # no record fits: the second pass is used
    c = rasterize_fast(cams, S, bg=BG, fisher_ids=ids, depth_weight=0.25, restrict=True, replay=True)
    assert torch.equal(c.fisher, a.fisher)
