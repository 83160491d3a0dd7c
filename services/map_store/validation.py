"""The map store's request validation and its update ops.

Every field of a map.query / map.update body is checked here (types, shapes, ranges,
indices unique and in range); a bad request raises `Rejected`, whose message goes back
as {"ok": False, "error": ...}. An update op is a pure function (current map, request
body) -> new pos_var [N] float32, registered in UPDATE_OPS.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable

import numpy as np

from shared.maps.splatmap import SplatMap

log = logging.getLogger("splatpilot.map_store")


MAX_POS_VAR = 100.0  # [m^2] a splat position variance above this (sigma 10 m) is refused: no real belief is that
#                  unsure, and one such value makes every tick infeasible (issue 13: pos_var = 1e30 was taken)


class Rejected(ValueError):
    """A request the store refuses; the message goes back as {"ok": False, "error": ...}."""


def _int(body: dict, name: str) -> int:
    v = body.get(name)
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
        raise Rejected(f"{name}: expected an integer, got {type(v).__name__ if name in body else 'nothing'}")
    return int(v)


def _number(body: dict, name: str) -> float:
    v = body.get(name)
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise Rejected(f"{name}: expected a number, got {type(v).__name__ if name in body else 'nothing'}")
    v = float(v)
    if not math.isfinite(v):
        raise Rejected(f"{name}: expected a finite number, got {v}")
    return v


def _vec3(body: dict, name: str) -> np.ndarray:
    a = _array(body, name, "iuf", "3 numbers").astype(np.float64)
    if a.shape != (3,) or not np.isfinite(a).all():
        raise Rejected(f"{name}: expected 3 finite numbers, got {a.tolist() if a.size < 10 else list(a.shape)}")
    return a


def _array(body: dict, name: str, kinds: str, what: str) -> np.ndarray:
    """A 1-D array of dtype kind in `kinds` from an ndarray or a list of numbers."""
    if name not in body:
        raise Rejected(f"{name}: missing")
    v = body[name]
    if isinstance(v, np.ndarray):
        a = v
    elif isinstance(v, (list, tuple)):
        if not all(isinstance(e, (int, float)) and not isinstance(e, bool) for e in v):
            raise Rejected(f"{name}: expected a list of {what}")
        a = np.asarray(v) if v else np.zeros(0, dtype=np.int64 if "i" in kinds else np.float64)
    else:
        raise Rejected(f"{name}: expected an array of {what}, got {type(v).__name__}")
    if a.dtype.kind not in kinds:
        raise Rejected(f"{name}: expected {what}, got dtype {a.dtype}")
    if a.ndim != 1:
        raise Rejected(f"{name}: expected a 1-D array, got shape {list(a.shape)}")
    return a


def _indices(body: dict, n: int) -> np.ndarray:
    idx = _array(body, "indices", "iu", "integers")
    if idx.size == 0:
        raise Rejected("indices: empty (nothing to update)")
    if idx.min() < 0 or idx.max() >= n:
        bad = idx[(idx < 0) | (idx >= n)][0]
        raise Rejected(f"indices: {int(bad)} is out of range 0..{n - 1}")
    idx = idx.astype(np.int64)
    if np.unique(idx).size != idx.size:
        raise Rejected("indices: contain duplicates")
    return idx


def _current_pos_var(m: SplatMap) -> np.ndarray:
    return np.zeros(len(m), dtype=np.float32) if m.pos_var is None else np.array(m.pos_var, dtype=np.float32)


def op_pos_var(m: SplatMap, body: dict) -> np.ndarray:
    """{"indices": int[K], "pos_var": float[K] finite >= 0}: set those splats' variance."""
    idx = _indices(body, len(m))
    val = _array(body, "pos_var", "iuf", "numbers")
    if val.shape != idx.shape:
        raise Rejected(f"pos_var: expected {idx.size} values (as indices), got {val.size}")
    val64 = val.astype(np.float64)
    if not np.isfinite(val64).all():
        raise Rejected(f"pos_var: non-finite value at position {int(np.argmax(~np.isfinite(val64)))}")
    if (val64 < 0).any():
        raise Rejected(f"pos_var: negative value at position {int(np.argmax(val64 < 0))}")
    if (val64 > MAX_POS_VAR).any():
        raise Rejected(f"pos_var: value too large at position {int(np.argmax(val64 > MAX_POS_VAR))} "
                       f"(at most {MAX_POS_VAR} m^2)")
    val32 = val64.astype(np.float32)
    pv = _current_pos_var(m)
    pv[idx] = val32
    return pv


def op_pos_var_scale(m: SplatMap, body: dict) -> np.ndarray:
    """{"indices": int[K], "factor": (0, 1]}: multiply those splats' variance."""
    idx = _indices(body, len(m))
    factor = _number(body, "factor")
    if not 0.0 < factor <= 1.0:
        raise Rejected(f"factor: expected a value in (0, 1], got {factor}")
    pv = _current_pos_var(m)
    pv[idx] = (pv[idx].astype(np.float64) * factor).astype(np.float32)
    return pv


OBS_WIDTH, OBS_HEIGHT, OBS_FOV_X_DEG = 64, 48, 60.0  # the observation camera (shared.perception.eig.ViewModel)


def _image(body: dict, name: str, shape: tuple[int, ...], lo: float, hi: float) -> np.ndarray | None:
    if body.get(name) is None:
        return None
    a = body[name]
    if not isinstance(a, np.ndarray) or a.dtype.kind not in "iuf":
        raise Rejected(f"{name}: expected a numeric array of shape {list(shape)}, got {type(a).__name__}")
    if a.shape != shape:
        raise Rejected(f"{name}: expected shape {list(shape)}, got {list(a.shape)}")
    a = a.astype(np.float64)
    if not np.isfinite(a).all() or (a < lo).any() or (a > hi).any():
        raise Rejected(f"{name}: expected finite values in [{lo}, {hi}]")
    return a


def op_observation(m: SplatMap, body: dict) -> np.ndarray:
    """{"pose": {"position": [3], "yaw": rad}, "rgb"?: [48, 64, 3] in [0, 1], "depth"?: [48, 64] >= 0}.

    The Fisher of the view (Camera.looking(position, yaw), 64x48, 60 deg) on the current belief
    map shrinks pos_var (shared.perception.belief.observe_pos_var: 1/sigma^2 += mean_a F_a / sigma_y^2).
    The Fisher of a Gaussian likelihood does not depend on the observed values: the images are
    checked (shape, range) and their residual against the belief's render is logged, no more.
    Rejected: no splat in view, or a view that informs no splat (nothing would change).
    """
    pose = body.get("pose")
    if not isinstance(pose, dict):
        raise Rejected(
            f"pose: expected {{position: [3], yaw}}, got {type(pose).__name__ if 'pose' in body else 'nothing'}"
        )
    position = _vec3(pose, "position")
    yaw = _number(pose, "yaw")
    rgb = _image(body, "rgb", (OBS_HEIGHT, OBS_WIDTH, 3), 0.0, 1.0)
    depth = _image(body, "depth", (OBS_HEIGHT, OBS_WIDTH), 0.0, 1e6)
    if m.pos_var is None or not (m.pos_var > 0).any():
        raise Rejected("observation: the map has no position variance to shrink (start the store with --pos-var)")
    from shared.perception.belief import observe_pos_var  # torch: imported on first use only
    from shared.perception.camera import Camera

    try:
        cam = Camera.looking(position, yaw, width=OBS_WIDTH, height=OBS_HEIGHT, fov_x_deg=OBS_FOV_X_DEG)
    except ValueError as e:
        raise Rejected(f"pose: {e}") from None
    pv, obs = observe_pos_var(m, cam)
    if len(obs.ids) == 0:
        raise Rejected("observation: no splat in view")
    if obs.n_informed == 0:
        raise Rejected(f"observation: the view informs none of the {len(obs.ids)} splats in its frustum")
    if rgb is not None or depth is not None:
        from shared.perception.render import render
        r = render(cam, m)
        res = []
        if rgb is not None:
            res.append(f"rgb rmse {float(np.sqrt(((r.rgb.numpy() - rgb) ** 2).mean())):.4f}")
        if depth is not None:
            res.append(f"depth rmse {float(np.sqrt(((r.depth.numpy() - depth) ** 2).mean())):.4f} m")
        log.info("map_store: observation residual vs the belief: %s", ", ".join(res))
    log.info("map_store: observation at %s yaw %.3f: %d splats in view, %d informed, mean var %.3g -> %.3g",
             np.round(position, 3).tolist(), yaw, len(obs.ids), obs.n_informed, obs.mean_var_before,
             obs.mean_var_after)
    return pv


UpdateOp = Callable[[SplatMap, dict], np.ndarray]
UPDATE_OPS: dict[str, UpdateOp] = {"pos_var": op_pos_var, "pos_var_scale": op_pos_var_scale,
                                   "observation": op_observation}
