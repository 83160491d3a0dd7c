"""Content digests of a splat map: the ones the map store reports and map files carry.

`map_digest(map)` is sha256 over every stored array (name, dtype, shape, bytes), with the
belief variance hashed separately so a server can cache the (large, immutable) base part:
digest = sha256(base | pos_var), base = `base_digest(map)` (every stored array but pos_var,
extras in name order). `hash_array` is the one way an array enters a digest (also used by
the derived files of shared.maps.mapfile).
"""

from __future__ import annotations

import hashlib

import numpy as np

from shared.maps.splatmap import SplatMap

__all__ = ["ARRAY_FIELDS", "OPTIONAL_FIELDS", "hash_array", "base_digest", "map_digest"]

ARRAY_FIELDS = ("means", "quats", "log_scales", "opacity_logits", "sh_dc")  # always present
OPTIONAL_FIELDS = ("sh_rest", "pos_var")


def hash_array(h: hashlib._Hash, name: str, a: np.ndarray) -> None:
    """Feed `name`, the dtype, the shape and the C-order bytes of `a` into `h`."""
    a = np.ascontiguousarray(a)
    h.update(f"{name}|{a.dtype.str}|{list(a.shape)}|".encode())
    h.update(memoryview(a.reshape(-1).view(np.uint8)))  # type: ignore[arg-type]  # ndarray has the buffer protocol


def base_digest(m: SplatMap) -> str:
    """sha256 (hex) of every stored array except pos_var (extras in name order)."""
    h = hashlib.sha256(b"splatmap-base-v1|")
    for name in ARRAY_FIELDS:
        hash_array(h, name, getattr(m, name))
    if m.sh_rest is not None:
        hash_array(h, "sh_rest", m.sh_rest)
    for name in sorted(m.extra):
        hash_array(h, f"extra.{name}", np.asarray(m.extra[name]))
    return h.hexdigest()


def map_digest(m: SplatMap, base: str | None = None) -> str:
    """Content digest of the whole map; `base` = base_digest(m) if already known."""
    h = hashlib.sha256(b"splatmap-v1|")
    h.update((base if base is not None else base_digest(m)).encode())
    if m.pos_var is None:
        h.update(b"|no-pos_var")
    else:
        hash_array(h, "pos_var", m.pos_var)
    return h.hexdigest()
