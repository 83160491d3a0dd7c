"""The gateway's two stores on disk: the accepted parameter set (`--params-file`, JSON
{"version", "params"}) and the goal table (`--goals-file`, JSON {"saved", "goals"}), each
written whole or not at all (shared.osutil.atomic_write), and the saver thread that writes the
goal table off the endpoints' path.

The in-memory tables and their lock live in services/gateway/state.py (`Gateway`); this module
only reads and writes the files.
"""

from __future__ import annotations

import collections
import contextlib
import json
import logging
import os
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path

from shared.osutil import atomic_write
from shared.params import Params
from shared.wire.codec import GOAL_STATUSES

log = logging.getLogger("splatpilot.gateway")


def write_text(path: str, text: str) -> None:
    """`text` to `path` atomically (temp file, fsync, rename, directory fsync)."""
    atomic_write(Path(path), lambda f: f.write(text.encode()))


# ----------------------------------------------------------------------------- parameters


def load_params(path: str | None) -> tuple[Params, int]:
    """The saved parameter set and its version; (Params(), 1) when there is no file.
    ValueError for a file that does not hold a valid set."""
    if not path or not os.path.exists(path):
        return Params(), 1
    with open(path) as f:
        saved = json.load(f)
    try:
        params = Params().updated(**saved["params"])
        version = int(saved["version"])
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"params file {path!r} is invalid: {e}") from e
    log.info("gateway: loaded params version %d from %s", version, path)
    return params, version


def save_params(path: str | None, params: Params, version: int) -> None:
    """Persist an accepted set (before it is committed and published); nothing without a path."""
    if not path:
        return
    write_text(path, json.dumps({"version": version, "params": params.as_dict()}, indent=1))


# ----------------------------------------------------------------------------- the goal table


def load_goals(path: str | None) -> collections.OrderedDict[str, dict]:
    """The goal table of `path` (empty when there is none). A file that does not parse is
    moved aside (<file>.bad) with a warning: the table only reports goals; the controller owns
    the goal it pursues (its own goal.json) and re-sends its status every second."""
    goals: collections.OrderedDict[str, dict] = collections.OrderedDict()
    if not path or not os.path.exists(path):
        return goals
    try:
        with open(path) as f:
            saved = json.load(f)
        for rec in saved["goals"]:
            if not isinstance(rec, dict) or not isinstance(rec.get("id"), str) or \
                    rec.get("status") not in (*GOAL_STATUSES, "pending"):
                raise ValueError(f"bad goal record {str(rec)[:200]}")
            goals[rec["id"]] = rec
    except (OSError, ValueError, KeyError, TypeError) as e:
        log.warning("gateway: goals file %s is unreadable (%s); moved to %s.bad, starting empty", path, e, path)
        with contextlib.suppress(OSError):
            os.replace(path, path + ".bad")
        return collections.OrderedDict()
    log.info("gateway: loaded %d goals from %s", len(goals), path)
    return goals


def goals_text(goals: Iterable[dict]) -> str:
    """The goals file's body (called under the state's lock: the records are live)."""
    return json.dumps({"saved": time.time(), "goals": list(goals)}, allow_nan=False)


class GoalSaver:
    """A thread that calls `save()` when the table changed (`mark()`), at most every 0.2 s
    (a kill -9 loses at most that)."""

    def __init__(self, save: Callable[[], None]) -> None:
        self._save = save
        self._dirty = threading.Event()  # the table changed: the saver thread writes it
        self._thread: threading.Thread | None = None
        self._stopping = False

    def mark(self) -> None:
        self._dirty.set()

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._loop, daemon=True, name="goals-saver")
            self._thread.start()

    def _loop(self) -> None:
        while not self._stopping:
            self._dirty.wait(1.0)
            if not self._dirty.is_set():
                continue
            self._dirty.clear()
            try:
                self._save()
            except (OSError, ValueError) as e:
                log.warning("gateway: could not save the goals: %s", e)
            time.sleep(0.2)  # a rate limit, not a wait for a peer

    def stop(self) -> None:
        """Stop the thread (its last pending write done, up to 2 s); the caller saves once more."""
        self._stopping = True
        if self._thread is not None:
            self._dirty.set()
            self._thread.join(2.0)
            self._thread = None
