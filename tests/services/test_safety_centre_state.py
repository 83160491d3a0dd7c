"""A sim.state exactly on a splat's centre (a crafted or unlucky state from the bus): the safety
service's terms and the controller's command for it, through the wire codec, on real ServiceNodes
over a real router. Before the barrier's centre convention (shared.safety.risk) the service's
terms_body raised ZeroDivisionError there (the per-state callback of the deployed loop)."""

import math

import numpy as np
import pytest

from benchmarks.barrier_room import room_map
from services.safety.service import _Current
from shared.params import Params
from shared.safety.spatial_index import SpatialIndex
from shared.wire.codec import decode, encode
from tests.services.split_pair import safety_and_controller

PRM = Params()


@pytest.fixture(scope="module")
def services(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("centre_state")
    with safety_and_controller(tmp) as (safety, ctl):
        sm = room_map(8000)
        safety.current = _Current(4, SpatialIndex(sm), PRM, 0)
        ctl.shield_map.use(4, SpatialIndex(sm))
        yield safety, ctl, sm


@pytest.mark.parametrize("off", [0.0, 1e-13])
@pytest.mark.parametrize("v", [(0.0, 0.0, 0.0), (0.8, 0.0, 0.0)])
def test_a_state_on_a_splat_centre_gets_terms_and_a_braking_command(services, off, v):
    safety, ctl, sm = services
    x = np.concatenate([np.asarray(sm.means[123], dtype=np.float64) + off, np.asarray(v)])
    terms = safety.terms_body({"stamp": 1, "epoch": "e", "x": x})  # old code: ZeroDivisionError
    assert terms is not None
    terms = decode(encode("safety.terms", terms))  # what crosses the bus
    assert terms["h"] < 0.0 and math.isfinite(terms["h"]) and np.isfinite(terms["grad"]).all()
    u, status, *_ = ctl.command(x, np.array([2.0, 0.0, 0.0]), terms, PRM, None, None)
    assert np.isfinite(u).all()
    # it does not push on into the splat: the nominal +x input is not what it commands
    assert status != "ok" or not np.allclose(u, [2.0, 0.0, 0.0]), (status, u)
