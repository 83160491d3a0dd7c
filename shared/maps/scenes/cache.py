"""The on-disk cache of big generated scenes (trained-like scenes of CACHE_MIN_SPLATS splats or
more): each entry is a map file (shared.maps.mapfile, memory-mapped read-only and shared by the
processes that load it), the splats' kinds (.npy) and the scene's metadata (.json), keyed by
the scene's name, seed, parameters and a digest of the generator's code.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from shared.maps import splatmap
from shared.maps.mapfile import open_mapfile, write_mapfile
from shared.maps.mapformat import MapFileError
from shared.maps.scenes.builder import Scene
from shared.osutil import atomic_write

__all__ = ["SCENE_CACHE_ENV", "CACHE_MIN_SPLATS", "scene_cache_dir", "cached_scene"]

SCENE_CACHE_ENV = "SPLATPILOT_SCENE_CACHE"
CACHE_MIN_SPLATS = 1_000_000  # trained-like scenes of this many splats or more are cached on disk


def scene_cache_dir() -> Path | None:
    """Where big generated scenes are kept: $SPLATPILOT_SCENE_CACHE ("off": no cache), else
    $XDG_CACHE_HOME/splatpilot/scenes (~/.cache/splatpilot/scenes)."""
    d = os.environ.get(SCENE_CACHE_ENV, "").strip()
    if d.lower() == "off":
        return None
    if d:
        return Path(d)
    base = os.environ.get("XDG_CACHE_HOME", "").strip() or str(Path.home() / ".cache")
    return Path(base) / "splatpilot" / "scenes"


def _generator_digest() -> str:
    """Digest of the code that generates scenes (the modules of this package and the map type):
    a change of the generator makes new cache entries, never a stale scene."""
    h = hashlib.sha256()
    for mod_file in (*sorted(Path(__file__).parent.glob("*.py")), Path(splatmap.__file__)):
        h.update(mod_file.read_bytes())
    return h.hexdigest()[:16]


def cached_scene(name: str, seed: int, overrides: dict[str, Any], n_splats: Any, build: Callable[[], Scene]) -> Scene:
    """Scene `name` (`build()` makes it) from the disk cache when it has `n_splats` >=
    CACHE_MIN_SPLATS and the cache is on (scene_cache_dir); else `build()` itself."""
    cache = scene_cache_dir()
    if cache is not None and isinstance(n_splats, int) and n_splats >= CACHE_MIN_SPLATS:
        return _cached_scene(cache, name, seed, overrides, build)
    return build()


def _cached_scene(cache: Path, name: str, seed: int, overrides: dict[str, Any], build: Callable[[], Scene]) -> Scene:
    """Scene `name` from the disk cache (its map memory-mapped read-only, shared between the
    processes that load it), generated and stored on a miss. One process generates, the others
    wait on a lock file; entries are written to a temporary name and renamed (a torn entry is
    never read; a garbled one is regenerated)."""
    key = hashlib.sha256(json.dumps([name, seed, sorted(overrides.items()), _generator_digest()],
                                    default=str).encode()).hexdigest()[:16]
    cache.mkdir(parents=True, exist_ok=True)
    meta_path = cache / f"{name}-s{seed}-{key}.json"

    def load() -> Scene | None:
        try:
            meta = json.loads(meta_path.read_text())
            _, m = open_mapfile(cache / meta["map_file"])
            kinds = np.load(cache / meta["kinds_file"], mmap_mode="r") if meta.get("kinds_file") else None
            return Scene(name=meta["name"], map=m, world_min=np.asarray(meta["world_min"]),
                         world_max=np.asarray(meta["world_max"]), fly_height=float(meta["fly_height"]),
                         start_radius=float(meta["start_radius"]), description=meta["description"],
                         kinds=kinds, start_arc=tuple(meta["start_arc"]), center=tuple(meta["center"]),
                         spacing=float(meta["spacing"]))
        except (OSError, ValueError, KeyError, TypeError, MapFileError):
            return None

    got = load()
    if got is not None:
        return got
    with open(cache / f"{name}-s{seed}-{key}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # another process may be generating it
        got = load()
        if got is not None:
            return got
        sc = build()
        vpath = write_mapfile(sc.map.with_pos_var(None), cache, 0)
        kinds_file = None
        if sc.kinds is not None:
            kinds_file = f"{name}-s{seed}-{key}.kinds.npy"
            kinds = np.ascontiguousarray(sc.kinds)
            atomic_write(cache / kinds_file, lambda f: np.save(f, kinds))
        meta = {"name": sc.name, "map_file": vpath.name, "kinds_file": kinds_file,
                "world_min": sc.world_min.tolist(), "world_max": sc.world_max.tolist(),
                "fly_height": sc.fly_height, "start_radius": sc.start_radius, "description": sc.description,
                "start_arc": list(sc.start_arc), "center": list(sc.center), "spacing": sc.spacing,
                "n_splats": len(sc.map), "generator": _generator_digest()}
        text = json.dumps(meta, indent=1).encode()

        def write_meta(f: BinaryIO) -> None:
            f.write(text)

        atomic_write(meta_path, write_meta)
        got = load()
        if got is None:
            raise RuntimeError(f"scene cache: {meta_path} was written but cannot be read back")
        return got
