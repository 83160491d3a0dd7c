"""The safety service warms each map version's barrier on its loader path (SafetyService.load_map ->
SafetyBarrier.warm_up), before the version takes over: its gradient front and the backup rounds' level
table are ready, so the version's first tick near a surface does not pay them (2-3 ms on indoor_500k).
A real map store and the service's own load_map over a real router."""

import numpy as np

from services.safety.service import SafetyConfig, SafetyService
from shared.safety.level_table import level_table
from shared.safety.lipschitz import _FRONTS
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode
from tests.helpers_proc import python_module, router, start_process


def test_a_loaded_version_is_warm_before_it_is_current(tmp_path):
    with router(tmp_path) as ep:
        with start_process(python_module("services.map_store", "--connect", ep, "--scene", "tiny"),
                           tmp_path / "map_store.log") as store, \
                ServiceNode("safety", Keys("r0"), zenoh_config(connect=[ep])) as node:
            store.wait_for_log("map_store: ready", timeout=60)
            svc = SafetyService(SafetyConfig(connect=[ep], model="double_integrator"), node)
            svc.load_map()
            cur = svc.current
            assert cur is not None
            assert not np.isnan(level_table(cur.barrier)).any(), "the level table was left for the ticks to fill"
            assert cur.index in _FRONTS, "the gradient front was left for the first tick near a surface"
            assert cur.risk_barrier.index is cur.index  # (the risk queries' barrier shares that front)
