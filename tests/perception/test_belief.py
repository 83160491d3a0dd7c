"""shared.perception.belief: the Laplace posterior of the splat positions from observed views."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from shared.maps.scenes import make_scene
from shared.params import Params
from shared.perception.belief import MapBelief, frustum_ids, means_fisher, observe_pos_var, posterior_pos_var
from shared.perception.eig import SIGMA_Y, ViewModel
from shared.safety.barrier import SafetyBarrier

V0 = 0.05 ** 2
VIEW = ViewModel()
POSE = (np.array([-1.2, 0.0, 0.6]), 0.0)  # looking at the tiny scene's objects along +x


@pytest.fixture(scope="module")
def tiny():
    return make_scene("tiny").map.with_pos_var(np.full(1708, V0, np.float32))


def test_posterior_known_answer_and_bounds() -> None:
    v = np.array([0.01, 0.01, 0.0, 0.04])
    F = np.array([[3.0, 3.0, 3.0], [0.0, 0.0, 0.0], [5.0, 5.0, 5.0], [1.0, 2.0, 6.0]])
    post = posterior_pos_var(v, F)
    s2 = SIGMA_Y ** 2
    np.testing.assert_allclose(post, [1 / (100 + 3 / s2), 0.01, 0.0, 1 / (25 + 3 / s2)], rtol=1e-12)
    assert post[1] == v[1]  # unseen: unchanged bit for bit
    assert (post <= v).all()


def test_posterior_is_recursive() -> None:
    """Two views applied one after the other equal their sum applied once (mean precision is linear)."""
    rng = np.random.default_rng(0)
    v = rng.uniform(1e-4, 1e-2, 50)
    F1, F2 = rng.exponential(2.0, (50, 3)), rng.exponential(0.5, (50, 3))
    np.testing.assert_allclose(posterior_pos_var(posterior_pos_var(v, F1), F2), posterior_pos_var(v, F1 + F2),
                               rtol=1e-12)


@pytest.mark.parametrize("bad, match", [
    (dict(prior_var=np.array([-1.0]), fisher_means=np.zeros((1, 3))), "prior_var"),
    (dict(prior_var=np.array([1.0]), fisher_means=np.zeros((2, 3))), "shape"),
    (dict(prior_var=np.array([1.0]), fisher_means=-np.ones((1, 3))), "fisher_means"),
    (dict(prior_var=np.array([1.0]), fisher_means=np.zeros((1, 3)), sigma_y=0.0), "sigma_y"),
])
def test_posterior_rejects_bad_arguments(bad, match) -> None:
    with pytest.raises(ValueError, match=match):
        posterior_pos_var(**bad)


def test_frustum_ids_match_projection(tiny) -> None:
    cam = VIEW.camera(*POSE)
    ids = frustum_ids(cam, tiny.means)
    behind = VIEW.camera(POSE[0], np.pi)  # looking away from everything
    assert len(ids) > 100 and len(frustum_ids(behind, tiny.means)) == 0
    uv, z = cam.project(tiny.means[ids])
    assert (z > cam.near).all() and (uv[:, 0] >= -8).all() and (uv[:, 0] <= 72).all()


@pytest.mark.slow  # ~4-8 s (--durations)
def test_observation_shrinks_seen_splats_only(tiny) -> None:
    cam = VIEW.camera(*POSE)
    pv, obs = observe_pos_var(tiny, cam)
    ids = frustum_ids(cam, tiny.means)
    out = np.setdiff1d(np.arange(len(tiny)), ids)
    np.testing.assert_array_equal(pv[out], tiny.pos_var[out])  # unseen: unchanged
    assert (pv <= tiny.pos_var).all()
    assert obs.n_informed > 0.5 * len(ids)
    assert obs.mean_var_after < 0.9 * obs.mean_var_before
    # the splats the view informs most are the ones facing the camera (front of the boxes)
    F = means_fisher(tiny, cam, ids).numpy()
    top = ids[np.argsort(-F.mean(1))[:20]]
    assert (pv[top] < 0.2 * V0).all()


def test_belief_matches_the_stateless_update_and_collapses_are_ordered(tiny) -> None:
    cams = [VIEW.camera(*POSE), VIEW.camera(np.array([0.0, -1.2, 0.6]), np.pi / 2)]
    m = tiny
    for c in cams:
        pv, _ = observe_pos_var(m, c)
        m = m.with_pos_var(pv)
    b = MapBelief(tiny, V0)
    for c in cams:
        b.observe(c)
    np.testing.assert_allclose(b.map.pos_var, m.pos_var, rtol=1e-5, atol=1e-12)
    assert b.eig_total > 0 and b.n_views == 2 and b.fisher_prior.n_views == 2
    prec = [MapBelief(tiny, V0, collapse=k) for k in ("mean_precision", "mean_variance", "max_variance")]
    for bb in prec:
        bb.H.copy_(b.H)
    v_p, v_m, v_x = (bb.pos_var() for bb in prec)
    assert (v_p <= v_m + 1e-15).all() and (v_m <= v_x + 1e-15).all() and (v_x <= V0).all()


@pytest.mark.slow  # ~4-8 s (--durations)
def test_second_look_gains_less(tiny) -> None:
    """EIG of the same view falls once it is in H (the belief and the EIG share H)."""
    b = MapBelief(tiny, V0)
    cam = VIEW.camera(*POSE)
    e_before = b.fisher_prior.eig(cam, frustum_ids(cam, tiny.means))
    o1 = b.observe(cam)
    o2 = b.observe(cam)
    assert o1.eig == pytest.approx(e_before, rel=1e-6)
    assert o2.eig < 0.5 * o1.eig


def test_looking_makes_h_s_less_conservative_near_the_observed_splats(tiny) -> None:
    p = Params()
    cam = VIEW.camera(*POSE)
    pv, _ = observe_pos_var(tiny, cam)
    probe = np.array([-0.6, 0.0, 0.6])  # in front of the boxes the camera saw
    behind = np.array([1.2, 0.0, 0.6])  # beyond them, near splats it did not see
    b0 = SafetyBarrier(tiny, p.eps, p.beta, p.r_v)
    b1 = SafetyBarrier(tiny.with_pos_var(pv), p.eps, p.beta, p.r_v)
    assert b1.h(probe) > b0.h(probe) + 1e-3
    assert b1.h(behind) >= b0.h(behind) - 1e-12


def test_means_fisher_equals_autograd_on_a_small_map() -> None:
    """sum over pixels of (d image / d mean)^2 by autograd through the reference renderer."""
    from shared.maps.splatmap import SplatMap
    from shared.perception.render import SplatTensors
    from shared.perception.render_reference import render_reference

    rng = np.random.default_rng(1)
    n = 4
    m = SplatMap.from_activated(means=np.c_[rng.uniform(1.5, 2.0, n), rng.uniform(-0.2, 0.2, n),
                                            rng.uniform(-0.15, 0.15, n)],
                                quats=np.tile([1.0, 0, 0, 0], (n, 1)), scales=np.full((n, 3), 0.06),
                                opacities=np.full(n, 0.7), rgb=rng.uniform(0.2, 0.8, (n, 3)))
    cam = ViewModel(width=12, height=9).camera(np.zeros(3), 0.0)
    S = SplatTensors.from_map(m)
    F = means_fisher(S, cam, np.arange(n), depth_weight=0.0).numpy()
    mu = S.means.clone().requires_grad_(True)
    rgb, _, _ = render_reference(cam, mu, S.quats, S.log_scales, S.opacity_logits, S.sh_dc)
    ref = np.zeros((n, 3))
    flat = rgb.reshape(-1)
    for k in range(flat.numel()):
        (g,) = torch.autograd.grad(flat[k], mu, retain_graph=True)
        ref += g.numpy() ** 2
    np.testing.assert_allclose(F, ref, rtol=1e-4, atol=1e-8)
