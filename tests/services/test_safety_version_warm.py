"""The safety service warms each map version's barrier on its loader path (SafetyService.load_map ->
SafetyBarrier.warm_up), before the version takes over: its gradient front and the backup rounds' level
table are ready, so the version's first tick near a surface does not pay them (2-3 ms on indoor_500k).
A real map store and the service's own load_map over a real router."""

import numpy as np
import pytest

from services.safety.service import SafetyConfig, SafetyService
from shared.safety.level_table import level_table
from shared.safety.lipschitz import _FRONTS
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode
from tests.helpers_proc import python_module, router, start_process


@pytest.fixture
def service(tmp_path):
    """A safety service over a real router, its first map version loaded from a real map store."""
    with router(tmp_path) as ep:
        with start_process(python_module("services.map_store", "--connect", ep, "--scene", "tiny"),
                           tmp_path / "map_store.log") as store, \
                ServiceNode("safety", Keys("r0"), zenoh_config(connect=[ep])) as node:
            store.wait_for_log("map_store: ready", timeout=60)
            svc = SafetyService(SafetyConfig(connect=[ep], model="double_integrator"), node)
            svc.load_map()
            yield svc


def test_a_loaded_version_is_warm_before_it_is_current(service):
    cur = service.current
    assert cur is not None
    assert not np.isnan(level_table(cur.barrier)).any(), "the level table was left for the ticks to fill"
    assert cur.index in _FRONTS, "the gradient front was left for the first tick near a surface"
    assert cur.risk_barrier.index is cur.index  # (the risk queries' barrier shares that front)


def test_parameters_are_applied_warm_by_the_loader_with_the_map(service):
    """on_params (a bus callback) only checks and keeps a parameter set; the loader thread's `update` applies
    it with its barrier warm (its level table filled, which the rounds would otherwise fill on the first ticks),
    and a map version loaded in the same pass keeps it: both are made on that one thread. A bad set changes
    nothing. On the code before, on_params built the new barrier on the callback, cold."""
    svc = service
    before = svc.current
    assert before is not None
    svc.on_params({"version": 3, "params": {"beta": 40.0}})
    assert svc.current is before  # kept, not applied on the callback
    svc.on_params({"version": 4, "params": {"beta": -1.0}})  # refused: the pending set stays version 3
    svc.on_map_version({"version": before.version + 1})  # a map version announced meanwhile
    svc.update()  # the loader's pass: the map, then the parameters
    cur = svc.current
    assert cur is not None and cur is not before
    assert cur.params_version == 3 and cur.params.beta == 40.0 and cur.barrier.beta == 40.0
    assert not np.isnan(level_table(cur.barrier)).any(), "the new barrier was left cold for the ticks"
    svc.update()  # nothing pending: nothing changes
    assert svc.current is cur
