"""The looking planner's view prediction through the eig service (issue 32 item 3).

`EigPredict.at(node, map_version)` is the shared.planning.lookpass Predict of one decision: the
Fisher of a view is the eig service's (a get on `eig/predict`, services/eig/predict.py), asked
once per (map_version, pose) and cached; the pos_var after n views is computed here with the same
formula as shared.perception.belief.ViewPredictor (posterior_pos_var with n * F, and never above
the prior). When the eig service does not answer (no reply within timeout_s, an error, a reply
that does not fit the belief) the prediction is unavailable: PredictUnavailable, which the
decision turns into a fallback with that reason (services/planner/looks.py), never a look on a guess.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from services.planner.looks import PredictUnavailable
from shared.maps.splatmap import SplatMap
from shared.perception.belief import posterior_pos_var
from shared.perception.eig import SIGMA_Y
from shared.planning.lookpass import Predict
from shared.wire.node import ServiceNode

PREDICT_TIMEOUT_S = 2.0


def fisher_from_reply(reply: dict[str, Any], n_splats: int) -> np.ndarray:
    """The dense Fisher [N, 3] float64 of an eig/predict reply, checked against the belief's N."""
    if reply.get("ok") is not True:
        raise PredictUnavailable(f"eig/predict: {reply.get('error', 'no answer')}")
    ids = np.asarray(reply.get("ids"))
    fisher = np.asarray(reply.get("fisher"))
    if ids.ndim != 1 or ids.dtype.kind not in "iu" or fisher.shape != (len(ids), 3) or fisher.dtype.kind != "f":
        raise PredictUnavailable(f"eig/predict: ids [K] integers and fisher [K, 3] expected, got "
                                 f"{ids.shape} {ids.dtype}, {fisher.shape} {fisher.dtype}")
    if len(ids) and (int(ids.min()) < 0 or int(ids.max()) >= n_splats):
        raise PredictUnavailable(f"eig/predict: ids outside [0, {n_splats}) (another map?)")
    if not (np.isfinite(fisher).all() and (fisher >= 0).all()):
        raise PredictUnavailable("eig/predict: fisher must be finite and >= 0")
    F = np.zeros((n_splats, 3))
    F[ids] = fisher
    return F


class EigPredict:
    """The eig service's Fisher per (map_version, pose), kept for the last `max_poses` poses."""

    def __init__(self, timeout_s: float = PREDICT_TIMEOUT_S, sigma_y: float = SIGMA_Y, max_poses: int = 64) -> None:
        self.timeout_s = float(timeout_s)
        self.sigma_y = float(sigma_y)
        self.max_poses = int(max_poses)
        self._fisher: dict[tuple[int, float, float, float, float], np.ndarray] = {}
        self.queries = 0

    def fisher(self, node: ServiceNode, map_version: int, m: SplatMap, position: np.ndarray,
               yaw: float) -> np.ndarray:
        p = np.asarray(position, dtype=np.float64).reshape(3)
        key = (int(map_version), round(float(p[0]), 6), round(float(p[1]), 6), round(float(p[2]), 6),
               round(float(yaw), 9))
        got = self._fisher.get(key)
        if got is not None:
            return got
        self.queries += 1
        replies = node.get(node.keys.eig_predict, "eig.predict",
                           {"map_version": int(map_version), "position": [float(v) for v in p], "yaw": float(yaw)},
                           timeout=self.timeout_s)
        if not replies:
            raise PredictUnavailable(f"eig/predict: no answer within {self.timeout_s:.1f} s (is the eig service up?)")
        F = fisher_from_reply(replies[0], len(m))
        if len(self._fisher) >= self.max_poses:
            self._fisher.pop(next(iter(self._fisher)))
        self._fisher[key] = F
        return F

    def at(self, node: ServiceNode, map_version: int) -> Predict:
        """The Predict of a decision on the belief of `map_version` (and the beliefs predicted from it:
        the same geometry, so the same Fisher)."""
        def predict(m: SplatMap, position: np.ndarray, yaw: float, n_views: int = 1) -> np.ndarray:
            if n_views < 0:
                raise ValueError(f"n_views: expected a count >= 0, got {n_views}")
            prior = np.zeros(len(m)) if m.pos_var is None else m.pos_var.astype(np.float64)
            F = self.fisher(node, map_version, m, position, yaw)
            post = posterior_pos_var(prior, n_views * F, self.sigma_y).astype(np.float32)
            return np.minimum(post, prior.astype(np.float32))
        return predict
