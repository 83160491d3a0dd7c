"""benchmarks.filter_ab's side, short: the closed loops it records are deterministic (the A/B reads a
difference between two trees as a change of decisions, so one tree run twice must agree exactly), every
model's ticks are there, and first_difference names the tick and the field that differ."""

import json
import math
import os
import subprocess
import sys

from benchmarks.filter_ab import MODELS, first_difference
from benchmarks.provenance import ROOT


def _side():
    env = dict(os.environ, PYTHONPATH=str(ROOT), NUMBA_NUM_THREADS="1")
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "filter_ab_side.py"), "indoor_100k", "2", "15",
                        *MODELS], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_side_is_deterministic_and_differences_are_found():
    a, b = _side(), _side()
    assert a["shared"].startswith(str(ROOT))
    for model in MODELS:
        da, db = a["models"][model]["decisions"], b["models"][model]["decisions"]
        assert len(da) == 30 and len(a["models"][model]["step_ms"]) == 30
        assert first_difference(da, db) is None
        modes = {d["mode"] for d in da}
        assert modes <= {"backup", "hocbf", "recovery", "first_order"}
    changed = [dict(d) for d in a["models"]["drone"]["decisions"]]
    changed[7]["u"] = [math.nextafter(changed[7]["u"][0], math.inf), *changed[7]["u"][1:]]  # one ulp
    assert first_difference(a["models"]["drone"]["decisions"], changed) == (7, ["u"])
