"""Fast rasteriser vs the per-pixel reference; camera conventions; culling."""

import math

import numpy as np
import pytest
import torch

from shared.maps.splatmap import SplatMap
from shared.perception.camera import Camera
from shared.perception.render import SplatTensors, rasterize, render
from shared.perception.render_reference import render_reference


def random_scene(seed: int, n: int = 30) -> SplatMap:
    rng = np.random.default_rng(seed)
    means = np.c_[rng.uniform(1.5, 4, n), rng.uniform(-1, 1, n), rng.uniform(-0.7, 0.7, n)]
    return SplatMap.from_activated(means, rng.normal(size=(n, 4)), rng.uniform(0.05, 0.4, (n, 3)),
                                   rng.uniform(0.3, 0.999, n), rng.uniform(0.05, 0.95, (n, 3)))


def test_camera_looking_axes():
    cam = Camera.looking([1.0, 2.0, 0.5], math.pi / 2, width=64, height=48, fov_x_deg=60)
    R = cam.rotation
    assert np.allclose(R.T @ R, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
    assert np.allclose(cam.forward, [0, 1, 0], atol=1e-12)
    assert np.allclose(R[:, 0], [1, 0, 0], atol=1e-12)  # right of +y is +x
    assert np.allclose(R[:, 1], [0, 0, -1], atol=1e-12)  # image y is world down
    uv, z = cam.project(np.array([[1.0, 5.0, 0.5], [2.0, 5.0, 0.5], [1.0, 5.0, 0.0]]))
    assert np.allclose(uv[0], [32, 24]) and np.isclose(z[0], 3.0)
    assert uv[1, 0] > 32 and uv[2, 1] > 24  # +x is to the right, lower is further down
    assert np.isclose(cam.fx, 32 / math.tan(math.radians(30)))
    cam3 = Camera.looking([0, 0, 0], np.array([1.0, 0.0, 1.0]))
    assert np.allclose(cam3.forward, np.array([1, 0, 1]) / math.sqrt(2))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fast_matches_reference(seed):
    m = random_scene(seed)
    S = SplatTensors.from_map(m)
    cam = Camera.looking([0, 0, 0], 0.1 * seed, width=12, height=10, fov_x_deg=60)
    bg = (0.2, 0.3, 0.4)
    r = render(cam, S, bg=bg)
    rgb, dsum, acc = render_reference(cam, S.means, S.quats, S.log_scales, S.opacity_logits, S.sh_dc, bg=bg)
    assert len(r.pairs.splat) > 100 and float(acc.max()) > 0.9  # a non-trivial, partly saturated image
    torch.testing.assert_close(r.rgb, rgb, rtol=0, atol=1e-11)
    torch.testing.assert_close(r.depth_sum, dsum, rtol=0, atol=1e-11)
    torch.testing.assert_close(r.alpha, acc, rtol=0, atol=1e-11)
    w = r.pairs.weight
    torch.testing.assert_close(w, r.pairs.alpha.double() * r.pairs.T)


def test_batched_views_match_single():
    m = random_scene(3)
    S = SplatTensors.from_map(m)
    cams = [Camera.looking([0, 0.1 * k, 0], 0.05 * k, width=12, height=10) for k in range(3)]
    rb = rasterize(cams, S)
    for k, c in enumerate(cams):
        torch.testing.assert_close(rb.rgb[k], render(c, S).rgb, rtol=0, atol=1e-12)


def test_culling_near_and_outside():
    # one splat in front, one behind the camera, one far left outside the image
    means = np.array([[2.0, 0, 0], [-2.0, 0, 0], [2.0, 50.0, 0]])
    m = SplatMap.from_activated(means, np.tile([1.0, 0, 0, 0], (3, 1)), np.full((3, 3), 0.1),
                                np.full(3, 0.9), np.full((3, 3), 0.5))
    cam = Camera.looking([0, 0, 0], 0.0, width=16, height=12)
    r = rasterize([cam], m, keep_pairs=True)
    assert r.n_visible == [1]
    assert set(r.pairs.splat.tolist()) == {0}
    assert float(r.alpha.max()) <= 0.99 + 1e-12


def test_transmittance_stop_rule():
    # 3 splats on the axis seen at the centre pixel: alphas 0.99 (capped), 0.985, 0.99.
    # T after two = 0.01 * 0.015 = 1.5e-4 >= 1e-4 (kept); the third would bring it below 1e-4.
    means = np.array([[2.0, 0, 0], [2.5, 0, 0], [3.0, 0, 0]])
    m = SplatMap.from_activated(means, np.tile([1.0, 0, 0, 0], (3, 1)), np.full((3, 3), 0.3),
                                np.array([1 - 1e-6, 0.985, 1 - 1e-6]), np.full((3, 3), 0.5))
    cam = Camera.looking([0, 0, 0], 0.0, width=3, height=3)
    r = render(cam, m)
    centre = r.pairs.pixel == 4
    assert r.pairs.splat[centre].tolist() == [0, 1]
    assert r.pairs.clamped[centre].tolist() == [True, False]
    assert math.isclose(float(r.alpha[1, 1]), 1 - 0.01 * 0.015, rel_tol=1e-6)
