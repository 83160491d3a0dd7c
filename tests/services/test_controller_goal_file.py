"""goal.json is written off the tick's thread (services.controller.service.GoalFile).

A goal's status changes inside the tick (GoalBook.reference); the write's fsync held a 200 Hz
tick for 65 ms when a goal was reached (docs/decisions/0001-goal-file-off-the-tick.md). Here a disk that holds every
fsync until it is let go: the caller's puts return while the writer waits, the newest record is
the one on disk, and every write happened on the writer's own thread."""

from __future__ import annotations

import json
import os
import threading
from pathlib import Path

import pytest

from services.controller.service import GoalFile


def test_puts_return_while_the_disk_holds_and_the_newest_record_wins(tmp_path: Path,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    gate, inside = threading.Event(), threading.Event()
    writers: list[str] = []
    real_fsync = os.fsync

    def held_fsync(fd: int) -> None:
        writers.append(threading.current_thread().name)
        inside.set()
        gate.wait(10.0)  # a slow disk, until the test lets it go
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", held_fsync)
    path = tmp_path / "controller" / "goal.json"
    gf = GoalFile(path)
    gf.put({"id": "g1", "status": "active"})
    assert inside.wait(10.0), "the writer never started"
    gf.put({"id": "g1", "status": "reached"})  # the tick goes on: these return with the disk held
    gf.put({"id": "g2", "status": "active"})
    assert not gf.flush(0.05), "the records were on disk while the disk was held: put() waited for it"
    gate.set()
    assert gf.flush(10.0)
    assert json.loads(path.read_text()) == {"id": "g2", "status": "active"}  # g1 'reached' was superseded
    assert gf.written == 2 and set(writers) == {"goal-file"}, (gf.written, writers)
    assert [p.name for p in path.parent.iterdir()] == ["goal.json"]  # no temporary file left


def test_a_write_that_fails_is_logged_and_the_next_one_lands(tmp_path: Path) -> None:
    blocker = tmp_path / "not_a_dir"
    blocker.write_text("x")  # goal.json's folder cannot be made under a file
    gf = GoalFile(blocker / "goal.json")
    gf.put({"id": "g1", "status": "active"})
    assert gf.flush(10.0) and gf.written == 0
    gf.path = tmp_path / "ok" / "goal.json"
    gf.put({"id": "g1", "status": "reached"})
    assert gf.flush(10.0) and gf.written == 1
    assert json.loads(gf.path.read_text())["status"] == "reached"
