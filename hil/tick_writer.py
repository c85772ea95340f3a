"""Recording a hardware trial's ticks off its control thread.

The control loop hands each tick's (status, frame) to :class:`TickWriter` and
goes on; a writer thread writes them in order, in batches (the trial's CSV and
SQLite rows, then the WebSocket status).  A slow disk or a locked database
delays the record, never the commands to the robots.  Nothing is dropped: the
queue is unbounded (a tick is a few hundred bytes; a ten-minute stall at 10 Hz
is about a megabyte) and :meth:`close` drains it.  If writing fails, the
writer reports it once through ``on_error`` (the trial manager stops the trial
with it, which ends in a stop command to every robot) and discards what comes
after: a trial that cannot be recorded does not go on.
"""
from __future__ import annotations

import queue
import threading
from typing import Callable

_END = object()
DRAIN_S = 30.0     # how long a trial's end waits for its queued tick rows


class TickWriter:
    def __init__(self, record: Callable[[list], None], on_error: Callable[[str], None],
                 max_batch: int = 500, name: str = "tick-writer"):
        self._record, self._on_error, self._max_batch = record, on_error, max_batch
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self.error: str | None = None
        self.written = 0
        self.max_backlog = 0        # the most ticks ever waiting in one batch
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def put(self, status: dict, frame) -> None:
        """Queue one tick (never blocks)."""
        self._q.put((status, frame))

    def close(self, timeout_s: float | None = 30.0) -> bool:
        """Write what is queued and stop.  False if the writer is still busy
        after ``timeout_s`` (a stalled store)."""
        self._q.put(_END)
        self._thread.join(timeout_s)
        return not self._thread.is_alive()

    def finish(self, error: str | None) -> str | None:
        """Close at a trial's end: the trial's ``error``, else why its rows were not
        all written (a stalled store or a failed write), else None."""
        if not self.close(DRAIN_S):
            return error or f"tick recording still stalled {DRAIN_S:.0f} s after the trial ended"
        if self.error:
            return error or f"recording failed: {self.error}"
        return error

    def _run(self) -> None:
        end = False
        while not end:
            batch = []
            item = self._q.get()
            while True:
                if item is _END:
                    end = True
                    break
                batch.append(item)
                if len(batch) >= self._max_batch:
                    break
                try:
                    item = self._q.get_nowait()
                except queue.Empty:
                    break
            if not batch or self.error is not None:
                continue
            self.max_backlog = max(self.max_backlog, len(batch))
            try:
                self._record(batch)
                self.written += len(batch)
            except Exception as e:
                self.error = f"{type(e).__name__}: {e}"
                try:
                    self._on_error(self.error)
                except Exception:
                    pass
