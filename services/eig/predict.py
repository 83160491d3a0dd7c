"""The eig service's `eig/predict` query: the Fisher of one candidate view, for the looking planner.

Request "eig.predict" {map_version, position [3], yaw} (shared/wire/validate.py checks the fields);
reply {map_version, geometry_since, ids [K] int32, fisher [K, 3] float32}: the diagonal Fisher of
the means of the splats the view sees (shared.perception.belief.ViewPredictor.fisher: frustum_ids,
then means_fisher on the numba kernels, the map store's observation camera), the rows that are
not zero, on this service's map. The Fisher depends on the geometry only (means, shapes,
opacities, colours), not on pos_var, which is all the map store's fusion changes: so the answer
holds for every version from `geometry_since` (the first version this service loaded with the
current geometry) to its current one. A request for a version outside that range (older, or newer
than the service reached within PREDICT_WAIT_S) is an error: the planner then treats the
prediction as unavailable (services/planner/predicting.py), never as a guess.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from shared.maps.splatmap import SplatMap
from shared.perception.belief import ViewPredictor
from shared.perception.eig import ViewModel

PREDICT_WAIT_S = 1.0  # a request for a version newer than the service's: wait this long for it to load


class PredictAnswer:
    """Answers eig/predict on the map the service holds (`current()`: (version, geometry_since, map) or None)."""

    def __init__(self, current: Callable[[], tuple[int, int, SplatMap] | None], reload: Callable[[], None],
                 view: ViewModel = ViewModel()) -> None:
        self.current = current
        self.reload = reload  # asks the service's loader for the newest version
        self.predictor = ViewPredictor(view, max_poses=4)  # dense [N, 3] each: few (the planner caches its own)
        self._lock = threading.Lock()  # one render at a time (the predictor's caches are not thread-safe)
        self.counters = {"predicted": 0, "predict_refused": 0}

    def _held(self, version: int) -> tuple[int, int, SplatMap]:
        deadline = time.monotonic() + PREDICT_WAIT_S
        asked = False
        while True:
            cur = self.current()
            if cur is not None and cur[1] <= version <= cur[0]:
                return cur
            if cur is not None and version < cur[1]:
                break  # older than this geometry: it cannot come back
            if time.monotonic() >= deadline:
                break
            if not asked:
                self.reload()
                asked = True
            time.sleep(0.05)
        self.counters["predict_refused"] += 1
        held = "no map yet" if cur is None else f"versions {cur[1]}..{cur[0]} (one geometry)"
        raise ValueError(f"map_version {version}: this service holds {held}; the prediction is unavailable")

    def __call__(self, body: dict[str, Any]) -> dict[str, Any]:
        version = int(body["map_version"])
        position = np.asarray(body["position"], dtype=np.float64).reshape(3)
        yaw = float(body["yaw"])
        current, since, m = self._held(version)
        with self._lock:
            F = self.predictor.fisher(m, position, yaw)  # [N, 3], 0 outside the view
        ids = np.flatnonzero(np.any(F > 0.0, axis=1)).astype(np.int32)  # K <= N
        self.counters["predicted"] += 1
        return {"map_version": current, "geometry_since": since, "ids": ids,
                "fisher": np.ascontiguousarray(F[ids], dtype=np.float32).reshape(-1, 3)}
