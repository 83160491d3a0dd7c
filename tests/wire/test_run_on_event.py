"""shared.wire.node.run_on_event: a failed call retried without a new event, when asked to."""

from __future__ import annotations

import logging
import threading

from shared.wire.node import run_on_event

log = logging.getLogger("test.run_on_event")


def _loader(fail_times: int) -> tuple[list[int], object]:
    calls: list[int] = []

    def fn() -> None:
        calls.append(1)
        if len(calls) <= fail_times:
            raise OSError("the map store is away")
    return calls, fn


def _run(event: threading.Event, stop: threading.Event, fn, retry_s: float | None) -> dict:
    out: dict = {}

    def body() -> None:
        out["failures"] = run_on_event(event, stop, fn, lambda: "load failed", log, retry_s=retry_s)
    t = threading.Thread(target=body, daemon=True)
    t.start()
    return {"thread": t, "out": out}


def test_with_retry_a_failed_load_is_made_again_until_it_succeeds(caplog):
    event, stop = threading.Event(), threading.Event()
    calls, fn = _loader(fail_times=3)
    event.set()
    with caplog.at_level(logging.WARNING, logger="test.run_on_event"):
        r = _run(event, stop, fn, retry_s=0.01)
        for _ in range(300):
            if len(calls) >= 4:
                break
            stop.wait(0.01)
        stop.set()
        r["thread"].join(2.0)
    assert len(calls) == 4 and r["out"]["failures"] == 3  # 3 failures, then the load that worked
    warned = [rec for rec in caplog.records if "load failed" in rec.getMessage()]
    assert len(warned) == 1  # the first failure only (then every 60th)


def test_without_retry_a_failed_load_waits_for_the_next_event():
    event, stop = threading.Event(), threading.Event()
    calls, fn = _loader(fail_times=1)
    event.set()
    r = _run(event, stop, fn, retry_s=None)
    stop.wait(0.5)
    assert len(calls) == 1  # no new event: not tried again
    event.set()
    for _ in range(100):
        if len(calls) == 2:
            break
        stop.wait(0.01)
    stop.set()
    r["thread"].join(2.0)
    assert len(calls) == 2 and r["out"]["failures"] == 1
