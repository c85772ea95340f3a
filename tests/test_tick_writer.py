"""The hardware loop's tick writer: ordered, nothing lost, never blocks the
control thread, and a write failure is reported once."""
from __future__ import annotations

import threading
import time

from hil.tick_writer import TickWriter


def test_ticks_are_written_in_order_and_close_drains_the_queue():
    got, errors = [], []
    gate = threading.Event()

    def record(batch):
        gate.wait(5)                          # the store is stalled until the gate opens
        got.extend(s["tick"] for s, _ in batch)

    w = TickWriter(record, errors.append)
    t0 = time.perf_counter()
    for i in range(2000):
        w.put({"tick": i}, None)
    put_s = time.perf_counter() - t0
    assert put_s < 0.5, f"put blocked while the store was stalled ({put_s:.2f} s for 2000 ticks)"
    assert got == []
    gate.set()
    assert w.close(10)
    assert got == list(range(2000))
    assert w.written == 2000 and errors == [] and w.error is None
    assert 1 < w.max_backlog <= 500            # stalled ticks went out in batches


def test_a_failing_store_is_reported_once_and_later_ticks_are_not_written():
    calls, errors = [], []

    def record(batch):
        calls.append(len(batch))
        if sum(calls) > 3:
            raise OSError("disk full")

    w = TickWriter(record, errors.append, max_batch=1)
    for i in range(10):
        w.put({"tick": i}, None)
    assert w.close(5)
    assert errors == ["OSError: disk full"] and w.error == "OSError: disk full"
    assert w.written == 3 and sum(calls) == 4      # the failing batch, then nothing more


def test_close_reports_a_store_that_stays_stalled():
    release = threading.Event()
    w = TickWriter(lambda batch: release.wait(10), lambda e: None)
    w.put({"tick": 0}, None)
    time.sleep(0.05)
    assert w.close(0.2) is False
    release.set()
    assert w.close(5)
