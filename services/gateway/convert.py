"""Conversions of the gateway: wire bodies to JSON, relay bodies without big arrays, map subsamples."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from shared.maps.splatmap import SplatMap

RELAY_MAX_ARRAY = 64  # eig.directions relay: arrays with more values than this are left out


def to_jsonable(obj: Any) -> Any:
    """Arrays to lists, numpy scalars to numbers, non-finite floats to None, bytes dropped."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items() if not isinstance(v, (bytes, bytearray, memoryview))}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind == "c":
            return to_jsonable(np.stack([obj.real, obj.imag], axis=-1).tolist())
        return to_jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return to_jsonable(obj.item())
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, (bytes, bytearray, memoryview)):
        return None
    return obj


def small_fields(body: dict, max_values: int = RELAY_MAX_ARRAY) -> dict:
    """`body` without its big arrays (masks, index lists): what a browser needs to draw."""
    out: dict = {}
    for k, v in body.items():
        if isinstance(v, np.ndarray) and v.size > max_values:
            continue
        if isinstance(v, (list, tuple)) and len(v) > max_values:
            continue
        out[k] = small_fields(v, max_values) if isinstance(v, dict) else v
    return out


def subsample_points(m: SplatMap, max_points: int) -> dict:
    """Every `stride`-th splat of the map (stride = ceil(len(m) / max_points)),
    as flat lists sorted by height (a top-down view draws the highest last):
    {n, stride, xyz [3n] m, rgb [3n] 0..255, opacity [n], pos_var [n] | None}."""
    stride = max(1, math.ceil(len(m) / max_points))
    if len(m) == 0:
        return {"n": 0, "stride": stride, "xyz": [], "rgb": [], "opacity": [], "pos_var": None}
    sub = m.subset(np.arange(0, len(m), stride))
    means = sub.means.astype(np.float64)
    order = np.argsort(means[:, 2], kind="stable")
    var = None if sub.pos_var is None else sub.pos_var.astype(np.float64)[order]
    return {
        "n": int(len(means)), "stride": stride,
        "xyz": np.round(means[order], 4).reshape(-1).tolist(),
        "rgb": np.round(sub.rgb[order] * 255).astype(int).reshape(-1).tolist(),  # SplatMap's SH -> RGB
        "opacity": np.round(sub.opacities[order], 3).tolist(),
        "pos_var": None if var is None else [float(f"{v:.4g}") for v in var],
    }
