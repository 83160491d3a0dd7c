"""eig/predict (issue 32 item 3): the eig service (a real subprocess, --predict with the double
integrator) answers the Fisher of a candidate view on its map, the same as the in-process
ViewPredictor; bad bodies get an error reply naming the field and the service goes on; a map
version it does not hold is refused, and the planner's side (services.planner.predicting.EigPredict)
turns that, or no eig service at all, into PredictUnavailable: the look decision a fallback."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from benchmarks.look_then_pass import SIDE_GAP, planner_factory, prior
from services.planner.looks import LookPlanner, PredictUnavailable
from services.planner.predicting import EigPredict
from shared.maps.scenes import make_scene
from shared.params import Params
from shared.perception.belief import ViewPredictor
from shared.perception.eig import ViewModel
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.mapwire import fetch_map
from shared.wire.node import ServiceNode
from tests.helpers_proc import python_module, router, start_process
from tests.lookpass_stack import GOAL, SCENE_DENSITY, SIGMA, START

KEYS = Keys("r0")


def seeing_pose(m) -> tuple[np.ndarray, float]:
    """A pose 2 m off the map's centre, looking at it."""
    c = np.asarray(m.means, dtype=np.float64).mean(axis=0)
    return c + np.array([-2.0, 0.0, 0.0]), 0.0


def test_eig_predict_answers_checks_and_refuses(tmp_path):
    with router(tmp_path) as ep:
        common = ("--connect", ep)
        with start_process(python_module("services.map_store", *common, "--scene", "tiny"),
                           tmp_path / "map_store.log") as store, \
                start_process(python_module("services.eig", *common, "--model", "double_integrator", "--predict"),
                              tmp_path / "eig.log") as eig, \
                ServiceNode("planner", KEYS, zenoh_config(connect=[ep])) as node:  # the planner's ACL role
            store.wait_for_log("map_store: ready", timeout=60)
            eig.wait_for_log("eig: ready", timeout=90)
            version, m = fetch_map(node, KEYS, timeout=30)
            position, yaw = seeing_pose(m)

            def ask(body: dict) -> dict:
                (reply,) = node.get(KEYS.eig_predict, "eig.predict", body, timeout=10)
                return reply

            good = {"map_version": version, "position": [float(v) for v in position], "yaw": yaw}
            r = ask(good)
            assert r["ok"] is True, r
            ids, fisher = np.asarray(r["ids"]), np.asarray(r["fisher"])
            assert ids.dtype == np.int32 and fisher.dtype == np.float32 and fisher.shape == (len(ids), 3)
            assert 0 < len(ids) <= len(m) and r["map_version"] == version and r["geometry_since"] <= version
            local = ViewPredictor(ViewModel()).fisher(m, position, yaw)  # the same camera, in this process
            np.testing.assert_array_equal(ids, np.flatnonzero(np.any(local > 0, axis=1)))
            np.testing.assert_allclose(fisher, local[ids], rtol=1e-6)

            for bad, field in (({**good, "position": [0.0, 1.0]}, "position"),
                               ({**good, "yaw": math.nan}, "yaw"),
                               ({**good, "yaw": "north"}, "yaw"),
                               ({**good, "map_version": -3}, "map_version"),
                               ({k: v for k, v in good.items() if k != "map_version"}, "map_version")):
                r = ask(bad)
                assert r["ok"] is False and field in r["error"], (bad, r)
            t0 = time.monotonic()
            r = ask({**good, "map_version": version + 1000})  # not held (and not coming): refused
            assert r["ok"] is False and f"map_version {version + 1000}" in r["error"], r
            assert time.monotonic() - t0 < 5.0

            # the planner's side: the same pos_var as the local predictor; a version not held -> unavailable
            n = 3
            ours = EigPredict().at(node, version)(m, position, yaw, n)
            np.testing.assert_allclose(ours, ViewPredictor(ViewModel())(m, position, yaw, n), rtol=1e-5)
            with pytest.raises(PredictUnavailable, match="map_version"):
                EigPredict().at(node, version + 1000)(m, position, yaw, 1)
            assert ask(good)["ok"] is True  # still answering after the bad ones
            assert eig.popen.poll() is None
        # no eig service: no answer within the timeout -> unavailable
        with ServiceNode("planner", KEYS, zenoh_config(connect=[ep])) as node:
            with pytest.raises(PredictUnavailable, match="no answer"):
                EigPredict(timeout_s=0.5).at(node, version)(m, position, yaw, 1)


def test_no_prediction_means_fallback_never_a_look():
    """A decision whose predictor raises PredictUnavailable (the eig service silent) is a fallback
    with that reason, the belief route, and no look (side_gap: with the local predictor it looks)."""
    scene = make_scene("side_gap", density=SCENE_DENSITY, y_high=3.2)
    h = scene.fly_height
    belief = scene.map.with_pos_var(prior(scene.map, SIGMA, SIDE_GAP).astype(np.float32))

    def silent(m, position, yaw, n):
        raise PredictUnavailable("eig/predict: no answer within 2.0 s")

    looks = LookPlanner(silent, 3.0, 0.5, 10)
    d, look = looks.decide(planner_factory(Params(), h), belief, np.array([*START, h]), np.array([*GOAL, h]), "g1")
    assert d.kind == "fallback" and look is None and "prediction is unavailable" in d.reason, d.reason
    assert d.route is not None and d.route.ok and looks.counters["predict_unavailable"] == 1
