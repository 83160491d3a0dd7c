"""SplatMap.with_pos_var: validates the new variance only, shares everything else."""

from __future__ import annotations

import numpy as np
import pytest

from shared.maps.scenes import make_scene


def test_with_pos_var_shares_the_geometry_and_validates_the_variance():
    m = make_scene("tiny").map
    cov = m.covariances  # cached on m
    pv = np.full(len(m), 0.01, np.float32)
    m1 = m.with_pos_var(pv)
    assert m1.means is m.means and m1.sh_dc is m.sh_dc and m1.extra is m.extra
    assert m1.covariances is cov and m1.pos_var is not None and np.array_equal(m1.pos_var, pv)
    assert not m1.pos_var.flags.writeable and pv.flags.writeable  # the caller's array is not frozen
    pv[0] = 5.0
    assert m1.pos_var[0] == np.float32(0.01)  # nor shared
    assert m1.with_pos_var(None).pos_var is None and m.pos_var is None
    assert m1.equals(m.with_pos_var(np.full(len(m), 0.01)))  # float64 in: stored as float32
    bad = np.full(len(m), 0.01)
    for v, msg in ((np.r_[bad[:-1], -1.0], "negative"), (np.r_[bad[:-1], np.nan], "non-finite"),
                   (bad[:-1], "rows"), (bad[:, None], "shape")):
        with pytest.raises(ValueError, match=msg):
            m.with_pos_var(v)
