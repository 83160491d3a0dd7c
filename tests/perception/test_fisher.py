"""Closed-form diagonal Fisher vs brute-force autograd Jacobians (float64)."""

import numpy as np
import pytest
import torch

from shared.maps.splatmap import SplatMap
from shared.perception.camera import Camera
from shared.perception.fisher import fisher_diag, fisher_packed, pack
from shared.perception.render import SplatTensors, rasterize
from shared.perception.render_reference import render_reference

BG = (0.2, 0.3, 0.4)
DW = 0.25


def scene(seed: int, n: int) -> SplatTensors:
    rng = np.random.default_rng(seed)
    means = np.c_[rng.uniform(1.5, 4, n), rng.uniform(-1, 1, n), rng.uniform(-0.7, 0.7, n)]
    m = SplatMap.from_activated(means, rng.normal(size=(n, 4)), rng.uniform(0.05, 0.4, (n, 3)),
                                rng.uniform(0.3, 0.999, n), rng.uniform(0.05, 0.95, (n, 3)))
    return SplatTensors.from_map(m)


def brute_force(render_fn, S: SplatTensors) -> torch.Tensor:
    """diag(J^T J) over pixels and channels (depth weighted) from the full autograd Jacobian."""
    J = torch.autograd.functional.jacobian(render_fn, (S.means, S.log_scales, S.opacity_logits, S.sh_dc),
                                           vectorize=True)
    return torch.cat([(J[0] ** 2).sum(0), (J[1] ** 2).sum(0), (J[2] ** 2).sum(0)[:, None], (J[3] ** 2).sum(0)], 1)


def assert_rel(a, b, tol=1e-9):
    scale = b.abs().max()
    assert scale > 0
    err = ((a - b).abs() / (b.abs() + 1e-12 * scale)).max()
    assert err < tol, f"max relative error {float(err):.3e}"


@pytest.mark.parametrize("seed,n", [(0, 5), (1, 15), (2, 30)])
def test_fisher_matches_autograd_of_renderer(seed, n):
    S = scene(seed, n)
    cam = Camera.looking([0, 0, 0], 0.05, width=12, height=10, fov_x_deg=60)

    def f(mu, ls, ol, sh):
        r = rasterize([cam], SplatTensors(mu, S.quats, ls, ol, sh), bg=BG)
        return torch.cat([r.rgb.reshape(-1), DW ** 0.5 * r.depth_sum.reshape(-1)])

    F = pack(fisher_diag(cam, S, depth_weight=DW, bg=BG))
    Fb = brute_force(f, S)
    assert (Fb[:, :7].sum(1) > 0).sum() >= min(n, 4)  # most splats are seen
    assert_rel(F, Fb)


def test_fisher_matches_autograd_of_reference():
    """Against the independent per-pixel loop (tiny: it is slow)."""
    S = scene(4, 6)
    cam = Camera.looking([0, 0, 0], 0.0, width=8, height=6, fov_x_deg=60)

    def f(mu, ls, ol, sh):
        rgb, d, _ = render_reference(cam, mu, S.quats, ls, ol, sh, bg=BG)
        return torch.cat([rgb.reshape(-1), DW ** 0.5 * d.reshape(-1)])

    assert_rel(pack(fisher_diag(cam, S, depth_weight=DW, bg=BG)), brute_force(f, S))


def test_subset_and_restriction_do_not_change_the_fisher():
    S = scene(5, 25)
    cams = [Camera.looking([0, 0, 0], a, width=12, height=10) for a in (0.0, 0.2)]
    full = fisher_packed(cams, S, None, restrict=False)
    ids = np.array([3, 7, 11, 20])
    sub = fisher_packed(cams, S, ids, restrict=True)
    torch.testing.assert_close(sub, full[:, ids], rtol=1e-12, atol=0)
    mask = np.zeros(25, dtype=bool)
    mask[ids] = True
    g = fisher_diag(cams[1], S, mask)
    assert set(g) == {"means", "log_scales", "opacity", "color"}
    assert g["means"].shape == (4, 3) and g["opacity"].shape == (4, 1)
    torch.testing.assert_close(pack(g), full[1, ids], rtol=1e-12, atol=0)


def test_occluded_splat_has_no_information():
    # splat 3 sits behind three large opaque walls: compositing stops before it everywhere
    means = np.array([[2.0, 0, 0], [2.1, 0, 0], [2.2, 0, 0], [4.0, 0, 0]])
    sc = np.array([[0.01, 3.0, 3.0]] * 3 + [[0.05] * 3])
    m = SplatMap.from_activated(means, np.tile([1.0, 0, 0, 0], (4, 1)), sc,
                                np.array([1 - 1e-6] * 3 + [0.9]), np.full((4, 3), 0.5))
    cam = Camera.looking([0, 0, 0], 0.0, width=8, height=6)
    F = pack(fisher_diag(cam, m, bg=(0, 0, 0)))
    assert float(F[3].abs().max()) == 0.0 and float(F[0].abs().max()) > 0
