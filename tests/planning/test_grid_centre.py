"""The risk grid at a voxel that sits exactly on a splat's centre reads the barrier's value there.

At the centre the AV@R risk's direction u = (mu - x)/|mu - x| is undefined; shared.safety.risk's
convention (and the barrier kernels') is rho := -c sqrt(max_j Sigma_jj + sigma^2) - r_v. The grid
used to floor |w|^2 at 1e-24, which at w = 0 gave -c sigma - r_v: for an elongated splat up to
c sqrt(Sigma_max) above the barrier (a voxel in the middle of a 0.3 m long splat read ~0.3 m clearer).
The voxel edge 0.125 m and the centre (0.375, 0.25, 0.5) are exact in binary, so the voxel centre
lo + ijk res equals mu exactly.
"""

from __future__ import annotations

import numpy as np
import pytest

from shared.maps.splatmap import SplatMap
from shared.planning.grid import build_risk_grid
from shared.safety.barrier import BruteForceBarrier
from shared.safety.risk import at_centre

EPS, BETA, R_V = 0.75, 50.0, 0.15


def one_long_splat() -> SplatMap:
    mu = np.array([[0.375, 0.25, 0.5], [1.5, 1.5, 1.5]], np.float32)  # the second one far, so h is mu's
    return SplatMap(means=mu, quats=np.tile(np.array([1.0, 0.0, 0.0, 0.0], np.float32), (2, 1)),
                    log_scales=np.log(np.array([[0.3, 0.01, 0.02], [0.01, 0.01, 0.01]], np.float32)),
                    opacity_logits=np.full(2, 3.0, np.float32), sh_dc=np.zeros((2, 3), np.float32))


def test_the_voxel_at_a_centre_reads_the_barriers_value():
    m = one_long_splat()
    g = build_risk_grid(m, EPS, BETA, R_V, np.zeros(3), np.ones(3), 0.125, h_free=0.14)
    ijk = np.array([3, 2, 4])
    x = g.centre(ijk)
    assert at_centre(x, m.means.astype(np.float64))[0]  # exactly at the first splat's centre
    h_true = BruteForceBarrier(m, EPS, BETA, R_V).h(x)
    assert h_true < -0.3  # the centre value: -c sqrt(0.3^2) - r_v, with c ~ 1.27
    assert g.h[tuple(ijk)] == pytest.approx(h_true, abs=1e-9)
    # a voxel one step along the long axis: the formula itself (nothing changed there)
    x1 = g.centre(ijk + np.array([1, 0, 0]))
    assert g.h[tuple(ijk + np.array([1, 0, 0]))] == pytest.approx(BruteForceBarrier(m, EPS, BETA, R_V).h(x1),
                                                                   abs=1e-9)
