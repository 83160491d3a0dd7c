"""The map store: serves the splat map and its belief variance, versioned and persisted.

    python -m services.map_store --scene tiny --persist /var/lib/splatpilot/map [--connect tcp/127.0.0.1:7447]

State: the loaded map (immutable), the per-splat belief variance `pos_var` and a version
(an int, 1 for a fresh store). Every accepted update bumps the version by one, is
persisted, and is announced on `keys.map_version`. Nothing else changes the map.

Queryable `keys.map_query` (kind "map.query"), by "op":
  summary                      -> {version, n_splats, bounds_min, bounds_max, source, has_pos_var, digest}
  chunk {k, chunk_size}        -> a chunk body (shared.wire.mapwire), of the current version
  whole                        -> chunk 0 of a single chunk (maps of <= MAX_CHUNK_SIZE splats only)
  region {lo[3], hi[3]}        -> {version, n, indices int64[n], <array fields of those splats>}
                                  (splats with lo <= mean <= hi; at most max_region_splats)
Queryable `keys.map_update` (kind "map.update"), by "op"; every op carries "base_version"
(and may carry "base_digest": then it must be the current map's digest, else refused),
which must equal the current version:
  pos_var {indices int[K], pos_var float[K]}   sets pos_var[indices] (finite, >= 0)
  pos_var_scale {indices int[K], factor}       multiplies pos_var[indices] by factor in (0, 1]
  observation {pose {position[3], yaw}, rgb?, depth?}  shrinks pos_var by the Fisher of that view
                                               (shared.perception.belief; docs/design/belief.md)
  -> {"ok": True, "version": new, "n_splats", "digest"}; on any error {"ok": False, "error"}
     and nothing changes. Indices must be integers, unique, in range, K >= 1.
Publishes `keys.map_version` (kind "map.version") {version, n_splats, digest} after each
update and at `version_hz` (late joiners).
With fuse_observations it subscribes `keys.sim_observation` (kind "sim.observation") and
applies each as an "observation" update on the current version, serialised with the
queried updates (one worker, the latest observation wins when it falls behind); a failed
fuse is logged and leaves the previous version.

An update op is a pure function (current map, request body) -> new pos_var [N] float32
registered in UPDATE_OPS; adding one (e.g. perception's "observation") is one function.

Persistence (persist_dir): `state.json` {format, version, n_splats, base_digest, digest,
source, pos_var_file} is the commit point; the belief variance is in
`pos_var-<version>.npy`; `updates.jsonl` is an append-only log of accepted updates. Files
are written to a temporary name, fsynced and renamed into place (os.replace), the array
before the state that names it, so a crash leaves the old or the new state, never a mix.
A restart with the same directory serves the same version and pos_var; a directory that
belongs to another map (base digest differs) is refused.
"""

from __future__ import annotations

import logging
import math
import os
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.common import NodeConfig
from services.map_store.persistence import Persistence
from services.map_store.validation import UPDATE_OPS, Rejected, UpdateOp, _int, _vec3
from shared.maps.digest import base_digest, map_digest
from shared.maps.mapfile import default_map_dir, open_mapfile, prune_mapdir, write_mapfile
from shared.maps.mapformat import MapFileError
from shared.maps.source import MapSource, load_map
from shared.maps.splatmap import SplatMap
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.mapwire import MAP_DIR_KEEP, MAX_CHUNK_SIZE, map_arrays, map_chunk
from shared.wire.node import ServiceNode

log = logging.getLogger("splatpilot.map_store")

SERVICE_NAME = "map_store"


@dataclass(frozen=True)
class MapStoreConfig(NodeConfig):  # connect, robot
    source: MapSource
    persist_dir: str | None = None  # None: nothing persisted (state lives as long as the process)
    initial_pos_var: float = 0.0  # uniform initial belief variance [m^2]; 0: none (or the PLY's)
    max_region_splats: int = 200_000
    version_hz: float = 1.0
    fuse_observations: bool = False  # apply sim.observation messages as "observation" updates
    prefix: str = "splatpilot"
    zenoh_config_file: str | None = None
    map_dir: str | None = None  # host map directory (shared.maps.mapfile); None: default_map_dir(); "": none
    keep_versions: int = MAP_DIR_KEEP
    site: str | None = None  # a fleet's site map: keys under <prefix>/<site>/map/*, observations of every robot

    def __post_init__(self) -> None:
        if self.keep_versions < 1:
            raise ValueError(f"keep_versions: expected >= 1, got {self.keep_versions}")
        if not (math.isfinite(self.initial_pos_var) and self.initial_pos_var >= 0):
            raise ValueError(f"initial_pos_var: expected a finite number >= 0, got {self.initial_pos_var}")
        if not 1 <= self.max_region_splats <= 10_000_000:
            raise ValueError(f"max_region_splats: expected 1..1e7, got {self.max_region_splats}")
        if not (math.isfinite(self.version_hz) and self.version_hz > 0):
            raise ValueError(f"version_hz: expected a positive number, got {self.version_hz}")


# ---------------------------------------------------------------------------- the store


class MapStore:
    """The map state and its request handlers (no transport; thread-safe)."""

    def __init__(self, base_map: SplatMap, source: str, *, persist_dir: str | None = None,
                 initial_pos_var: float = 0.0, max_region_splats: int = 200_000,
                 map_dir: str | os.PathLike[str] | None = None, keep_versions: int = MAP_DIR_KEEP) -> None:
        self.source = source
        self.map_dir = Path(map_dir) if map_dir is not None else None
        self.keep_versions = int(keep_versions)
        self.max_region_splats = int(max_region_splats)
        self.update_ops: dict[str, UpdateOp] = dict(UPDATE_OPS)
        self.query_ops: dict[str, Callable[[dict], dict]] = {
            "summary": self._q_summary, "chunk": self._q_chunk, "whole": self._q_whole, "region": self._q_region,
        }
        self._lock = threading.RLock()
        plain = base_map.with_pos_var(None)
        self._base_digest = base_digest(plain)
        n = len(plain)
        pos_var = base_map.pos_var
        if initial_pos_var > 0:
            pos_var = np.full(n, initial_pos_var, dtype=np.float32)
        self._persist = Persistence(persist_dir) if persist_dir is not None else None
        version = 1
        loaded = self._persist.load() if self._persist is not None else None
        if loaded is not None:
            state, pv = loaded
            if state.get("base_digest") != self._base_digest or state.get("n_splats") != n:
                raise RuntimeError(
                    f"persist dir {persist_dir} holds the state of another map ({state.get('source')!r}, "
                    f"{state.get('n_splats')} splats, base digest {str(state.get('base_digest'))[:12]}...), "
                    f"not of {source!r} ({n} splats, {self._base_digest[:12]}...); use another dir or clear it")
            if pv is not None and pv.shape != (n,):
                raise RuntimeError(f"persist dir {persist_dir}: pos_var has shape {list(pv.shape)}, expected [{n}]")
            version, pos_var = int(state["version"]), pv
            log.info("map_store: restored version %d from %s", version, persist_dir)
        self._map = plain.with_pos_var(pos_var)
        self._version = version
        self._digest = map_digest(self._map, self._base_digest)
        self._map = self._to_map_dir(self._map, self._version, self._digest)
        if self._persist is not None and loaded is None:
            try:
                self._persist.save(self._state_record(), self._map.pos_var)
            except OSError:  # a full or read-only disk: serve the map, degraded (Persistence.fault, logged)
                pass
        lo, hi = (self._map.bounds() if n else (np.zeros(3), np.zeros(3)))
        self._bounds = (lo.tolist(), hi.tolist())

    def disk_fault(self) -> str | None:
        """Why persistence runs degraded (a disk fault), None while it does not."""
        return self._persist.degraded() if self._persist is not None else None

    def _to_map_dir(self, m: SplatMap, version: int, digest: str) -> SplatMap:
        """Write version `version` into the map dir and serve the memory-mapped file (its pages
        are shared with the services of this host); `m` itself without a map dir."""
        if self.map_dir is None:
            return m
        t0 = time.perf_counter()
        try:
            path = write_mapfile(m, self.map_dir, version, base_digest=self._base_digest, digest=digest)
            _, mapped = open_mapfile(path)
        except (MapFileError, OSError) as e:
            log.error("map_store: cannot write version %d into the map dir %s: %s (services fetch it by "
                      "chunks)", version, self.map_dir, e)
            return m
        removed = prune_mapdir(self.map_dir, keep=self.keep_versions)
        log.info("map_store: version %d in %s (%.2f s)%s", version, path, time.perf_counter() - t0,
                 f"; removed {len(removed)} old file(s)" if removed else "")
        return mapped

    # -- state
    def snapshot(self) -> tuple[int, SplatMap, str]:
        with self._lock:
            return self._version, self._map, self._digest

    @property
    def version(self) -> int:
        return self.snapshot()[0]

    def _state_record(self) -> dict:
        return {"version": self._version, "n_splats": len(self._map), "base_digest": self._base_digest,
                "digest": self._digest, "source": self.source, "t": time.time()}

    def version_notice(self) -> dict:
        version, m, digest = self.snapshot()
        return {"version": version, "n_splats": len(m), "digest": digest}

    # -- queries
    def query(self, body: dict) -> dict:
        op = body.get("op")
        handler = self.query_ops.get(op) if isinstance(op, str) else None
        if handler is None:
            return {"ok": False, "error": f"op: expected one of {sorted(self.query_ops)}, got {op!r}"}
        try:
            return handler(body)
        except Rejected as e:
            return {"ok": False, "error": str(e)}
        except ValueError as e:  # from shared.wire.mapwire argument checks
            return {"ok": False, "error": str(e)}

    def _q_summary(self, body: dict) -> dict:
        version, m, digest = self.snapshot()
        return {"version": version, "n_splats": len(m), "bounds_min": self._bounds[0], "bounds_max": self._bounds[1],
                "source": self.source, "has_pos_var": m.pos_var is not None, "digest": digest,
                "max_chunk_size": MAX_CHUNK_SIZE, "max_region_splats": self.max_region_splats}

    def _q_chunk(self, body: dict) -> dict:
        version, m, _ = self.snapshot()
        return map_chunk(m, version, body.get("k"), body.get("chunk_size", 50_000))

    def _q_whole(self, body: dict) -> dict:
        version, m, _ = self.snapshot()
        if len(m) > MAX_CHUNK_SIZE:
            raise Rejected(f"whole: the map has {len(m)} splats (> {MAX_CHUNK_SIZE}); fetch it by chunks "
                           f"(op chunk, or shared.wire.mapwire.fetch_map)")
        return map_chunk(m, version, 0, max(1, len(m)))

    def _q_region(self, body: dict) -> dict:
        lo, hi = _vec3(body, "lo"), _vec3(body, "hi")
        if (lo > hi).any():
            raise Rejected(f"region: lo {lo.tolist()} must be <= hi {hi.tolist()}")
        version, m, _ = self.snapshot()
        means = m.means
        inside = np.all((means >= lo.astype(np.float32)) & (means <= hi.astype(np.float32)), axis=1)
        idx = np.flatnonzero(inside).astype(np.int64)
        if idx.size > self.max_region_splats:
            raise Rejected(f"region: {idx.size} splats in the box, more than {self.max_region_splats}; "
                           f"use a smaller box or fetch the map by chunks (op chunk)")
        return {"version": version, "n": int(idx.size), "indices": idx, **map_arrays(m, idx)}

    # -- updates
    def update(self, body: dict) -> tuple[dict, dict | None]:
        """Apply one update request: (reply, version notice to publish or None)."""
        # the op runs on a snapshot outside the lock (an observation's Fisher takes a while and
        # queries must not wait for it); the commit re-checks the version under the lock
        try:
            op = body.get("op")
            fn = self.update_ops.get(op) if isinstance(op, str) else None
            if fn is None:
                raise Rejected(f"op: expected one of {sorted(self.update_ops)}, got {op!r}")
            base = _int(body, "base_version")
            version, m, digest = self.snapshot()
            if base != version:
                raise Rejected(f"unknown/stale version: base_version {base}, current version {version}")
            given = body.get("base_digest")
            if given is not None and given != digest:  # a given digest must be the current map's
                raise Rejected(f"base_digest: {str(given)[:16]!r} is not the digest of version {version}")
            pos_var = fn(m, body)
            if not (isinstance(pos_var, np.ndarray) and pos_var.shape == (len(m),)):
                raise RuntimeError(f"update op {op!r} returned no pos_var of shape [{len(m)}]")
            new_map = m.with_pos_var(pos_var)  # validates finite, >= 0
        except Rejected as e:
            log.info("map_store: rejected update: %s", e)
            return {"ok": False, "error": str(e)}, None
        with self._lock:
            if self._version != base:
                log.info("map_store: rejected update: version changed while computing it")
                return {"ok": False, "error": f"unknown/stale version: base_version {base}, the map moved to "
                                              f"version {self._version} while the update was computed"}, None
            new_version = self._version + 1
            new_digest = map_digest(new_map, self._base_digest)
            if self._persist is not None:
                record = {**self._state_record(), "version": new_version, "digest": new_digest, "t": time.time()}
                try:
                    self._persist.save(record, new_map.pos_var)
                except OSError as e:  # logged once by Persistence.fault (degraded: disk)
                    log.debug("map_store: cannot persist version %d: %s", new_version, e)
                    return {"ok": False, "error": f"cannot persist the update: {e}"}, None
            new_map = self._to_map_dir(new_map, new_version, new_digest)  # before it is announced
            self._map, self._version, self._digest = new_map, new_version, new_digest
            if self._persist is not None:
                n_idx = int(np.size(body.get("indices"))) if "indices" in body else None
                try:
                    self._persist.append_log({"version": new_version, "op": op, "base_version": base,
                                              "n_indices": n_idx, "digest": new_digest, "t": time.time()})
                except OSError as e:  # the state is committed; the log is for people
                    log.warning("map_store: cannot append to the update log: %s", e)
            notice = {"version": new_version, "n_splats": len(new_map), "digest": new_digest}
            return {"ok": True, **notice}, notice


# ---------------------------------------------------------------------------- process


class ObservationFuser:
    """sim.observation -> "observation" update on the current version, in one worker thread.

    Observations arriving while one is being fused replace each other (the latest wins):
    the belief is a function of the views fused, and a stale one is worth less than a fresh one.
    """

    def __init__(self, store: MapStore, apply: Callable[[dict], dict]) -> None:
        self.store = store
        self.apply = apply
        self._cv = threading.Condition()
        self._pending: dict | None = None
        self._stop = False
        self.fused = 0
        self.failed = 0
        self.dropped = 0
        self._thread = threading.Thread(target=self._run, name="observation-fuser", daemon=True)

    def offer(self, body: dict) -> None:
        with self._cv:
            if self._pending is not None:
                self.dropped += 1
            self._pending = body
            self._cv.notify()

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify()
        self._thread.join(5.0)

    def _run(self) -> None:
        while True:
            with self._cv:
                while self._pending is None and not self._stop:
                    self._cv.wait()
                if self._stop:
                    return
                body, self._pending = self._pending, None
            update = {"op": "observation", "base_version": self.store.version, "pose": body.get("pose"),
                      "rgb": body.get("rgb"), "depth": body.get("depth")}
            try:
                reply = self.apply(update)
            except Exception:  # the store is unchanged: update() commits only on success
                log.exception("map_store: fusing observation %s failed", body.get("stamp"))
                self.failed += 1
                continue
            if reply.get("ok"):
                self.fused += 1
            else:
                self.failed += 1
                log.info("map_store: observation %s not fused: %s", body.get("stamp"), reply.get("error"))


def main(config: MapStoreConfig, stop: threading.Event | None = None) -> int:
    """Run the map store until `stop` is set (or SIGINT/SIGTERM when run as the main thread)."""
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    t0 = time.perf_counter()
    source = config.source.describe()
    map_dir = default_map_dir() if config.map_dir is None else (Path(config.map_dir) if config.map_dir else None)
    store = MapStore(load_map(config.source), source, persist_dir=config.persist_dir,
                     initial_pos_var=config.initial_pos_var, max_region_splats=config.max_region_splats,
                     map_dir=map_dir, keep_versions=config.keep_versions)
    version, m, digest = store.snapshot()
    log.info("map_store: %s, %d splats, version %d, loaded in %.2f s", source, len(m), version,
             time.perf_counter() - t0)
    keys = Keys(config.robot, config.prefix, config.site)
    cfg = zenoh_config(connect=config.connect or None, config_file=config.zenoh_config_file)
    with ServiceNode(SERVICE_NAME, keys, cfg) as node:
        publish_lock = threading.Lock()  # notices go out in version order

        def publish_notice(notice: dict | None = None) -> None:
            with publish_lock:
                node.publish(keys.map_version, "map.version", notice or store.version_notice())

        def on_update(body: dict) -> dict:
            with publish_lock:  # taken before the store's lock: the notice of v+1 follows v's
                reply, notice = store.update(body)
                if notice is not None:
                    node.publish(keys.map_version, "map.version", notice)
            return reply

        node.degraded["disk"] = store.disk_fault  # persistence stopped by a full or read-only disk
        node.queryable(keys.map_query, store.query, kind="map.query")
        node.queryable(keys.map_update, on_update, kind="map.update")
        fuser = None
        if config.fuse_observations:
            fuser = ObservationFuser(store, on_update)
            obs_key = keys.all_robots("sim/observation") if config.site is not None else keys.sim_observation
            node.subscribe(obs_key, "sim.observation", fuser.offer)  # a site fuses every robot's
            fuser.start()
        publish_notice()
        node.announce()
        print(f"map_store: ready version={version} n_splats={len(m)} digest={digest[:12]}", flush=True)
        period = 1.0 / config.version_hz
        while not stop.wait(period):
            publish_notice()
        if fuser is not None:
            fuser.stop()
    log.info("map_store: closed")
    return 0
