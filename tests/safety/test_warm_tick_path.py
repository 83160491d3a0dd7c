"""After SafetyBarrier.warm_up, the filter's tick compiles and loads no numba kernel.

The first call of a numba kernel in a process compiles it or loads it from numba's cache
(10-15 ms each when cached): in a 200 Hz loop that is a missed tick, and it fell on the first
tick near a surface, where the backup row's small sample kernels are first used (issue 31: the
first two steps of every fresh run on indoor_500k took 9-14 ms). Checked in a fresh interpreter
(this one has compiled everything already), the filters built before the ticks (as a service builds them
when it starts), over closed loops of the double integrator (backup,
hocbf and recovery modes, the shield at x+), the drone and the unicycle on an indoor stand-in.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

SCRIPT = r"""
import json
import numba.core.dispatcher as dispatcher
import numpy as np
from benchmarks.barrier_room import walk
from shared.maps.scenes import make_scene
from shared.params import Params
from shared.safety.barrier import SafetyBarrier
from shared.safety.dynamics import DoubleIntegrator3D, Drone, Unicycle
from shared.safety.filter import SafetyFilter
from shared.safety.nominal import accel_input, pd_double_integrator, unicycle_goto

prm = Params()
m = make_scene("indoor_100k").map
pts = walk(m, 2, 100, seed=7)
bar = SafetyBarrier(m, prm.eps, prm.beta, prm.r_v, prm.barrier_tol)
bar.warm_up()
models = (DoubleIntegrator3D(), Drone(), Unicycle(height=float(pts[0][2])))
# built before the ticks, as a service builds its filter when it starts: the QP loads the second solve's
# kernel then (shared.safety.qp_hard_kernels.warm_up)
filters = [SafetyFilter(model, bar, prm) for model in models]
loads = []
compile_for_args = dispatcher.Dispatcher._compile_for_args
def spy(self, *args, **kwargs):  # a call with no overload in memory: a compile or a cache load
    loads.append(self.py_func.__module__ + "." + self.py_func.__name__)
    return compile_for_args(self, *args, **kwargs)
dispatcher.Dispatcher._compile_for_args = spy
out = {}
for model, filt in zip(models, filters):
    modes, shield_checks = set(), 0
    for leg in range(2):
        x, goal = model.state_from(pts[leg * 100]), pts[leg * 100 + 99]
        for _ in range(100):
            if model.position_relative_degree == 2:
                pv = np.concatenate([model.position(x), model.position_velocity(x)])
                u = accel_input(model, x, pd_double_integrator(pv, goal, prm), prm)
            else:
                u = unicycle_goto(x, goal, prm)
            res = filt.step(x, u)
            modes.add(res.info["safety_mode"])
            shield_checks += res.info["shield_checks"]
            x = model.step(x, res.u, 1.0 / prm.control_hz)
    out[model.name] = {"modes": sorted(modes), "shield_checks": shield_checks, "loads": loads[:]}
    loads.clear()
print(json.dumps(out))
"""


def test_no_kernel_is_compiled_or_loaded_on_the_tick_after_warm_up():
    r = subprocess.run([sys.executable, "-c", SCRIPT], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    for name in ("double_integrator", "drone"):  # the backup form's modes were all met, the shield ran
        assert {"backup", "hocbf", "recovery"} <= set(out[name]["modes"]), out[name]
        assert out[name]["shield_checks"] > 0, out[name]
    assert out["unicycle"]["modes"] == ["first_order"], out["unicycle"]
    for name, o in out.items():
        assert o["loads"] == [], f"{name}: kernels first called on the tick: {o['loads']}"
