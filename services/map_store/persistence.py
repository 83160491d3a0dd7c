"""The map store's persistence: state.json (the commit point), pos_var-<version>.npy and
updates.jsonl in one directory, each written to a temporary name, fsynced and renamed
into place (see services/map_store/service.py for the layout's guarantees).

Disk faults (a full or read-only disk: ENOSPC, EROFS, EIO; issue 33): `fault` (services.diskfault)
says so, logged once, and the map store's heartbeat carries it (degraded: disk). A save that
fails still raises OSError: the update is refused and the map stays at the committed version
(a restart never goes back a version); the next save tries again and clears the fault. The
update log is for people: a failed append is only counted in the fault, never raised."""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import numpy as np

from services.diskfault import DiskFault
from shared.osutil import atomic_write

log = logging.getLogger("splatpilot.map_store")

STATE_FORMAT = 1


class Persistence:
    """state.json + pos_var-<version>.npy + updates.jsonl in one directory."""

    def __init__(self, directory: str | os.PathLike) -> None:
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.state_path = self.dir / "state.json"
        self.log_path = self.dir / "updates.jsonl"
        self.fault = DiskFault(f"map_store: persist dir {self.dir}", log)
        self.log_fault = DiskFault(f"map_store: update log {self.log_path}", log)

    def load(self) -> tuple[dict, np.ndarray | None] | None:
        """(state, pos_var or None) if a state was persisted, else None."""
        if not self.state_path.exists():
            return None
        try:
            state = json.loads(self.state_path.read_text())
            if state.get("format") != STATE_FORMAT:
                raise ValueError(f"format {state.get('format')!r}, expected {STATE_FORMAT}")
            pos_var = None
            if state.get("pos_var_file"):
                pos_var = np.load(self.dir / state["pos_var_file"], allow_pickle=False)
        except (OSError, ValueError, KeyError) as e:
            raise RuntimeError(f"persist dir {self.dir}: cannot read the persisted state: {e}") from e
        return state, pos_var

    def save(self, state: dict, pos_var: np.ndarray | None) -> None:
        """Persist atomically: the array first, then state.json naming it (the commit). OSError
        (a disk fault) is raised after `fault` records it."""
        try:
            self._save(state, pos_var)
        except OSError as e:
            self.fault.failed(e)
            raise
        self.fault.ok()

    def _save(self, state: dict, pos_var: np.ndarray | None) -> None:
        version = int(state["version"])
        name = None
        if pos_var is not None:
            name = f"pos_var-{version:010d}.npy"
            atomic_write(self.dir / name, lambda f: np.save(f, np.asarray(pos_var, dtype=np.float32),
                                                             allow_pickle=False))
        state = {**state, "format": STATE_FORMAT, "pos_var_file": name}
        atomic_write(self.state_path, lambda f: f.write(json.dumps(state, indent=1).encode()))
        for old in self.dir.glob("pos_var-*.npy"):  # earlier versions: no longer referenced
            if old.name != name:
                try:
                    old.unlink()
                except OSError:
                    pass

    def append_log(self, entry: dict) -> None:
        """Append to updates.jsonl; a disk fault is recorded in log_fault (logged once), not raised."""
        if not self.log_fault.may_try():
            return
        try:
            with open(self.log_path, "a", encoding="utf-8") as f:
                f.write(json.dumps(entry) + "\n")
                f.flush()
                os.fsync(f.fileno())
        except OSError as e:
            self.log_fault.failed(e)
            return
        self.log_fault.ok()

    def degraded(self) -> str | None:
        """Why the persistence runs degraded (the heartbeat's "disk"), None while it does not."""
        return self.fault.reason or self.log_fault.reason
