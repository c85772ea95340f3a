"""The one ``select`` thread the virtual robots' pty and TCP servers share
(:mod:`sim_fallback.robot_servers`); pass ``loop=`` to host many robots on it."""
from __future__ import annotations

import collections
import heapq
import itertools
import os
import selectors
import threading
import time
from typing import Callable


class ServerLoop:
    """One daemon thread running a ``selectors`` (epoll) loop over any number
    of endpoints.  Registration changes from other threads are queued to the
    loop thread, so the selector is only ever touched by its own thread."""

    def __init__(self, name: str = "virtual-epuck-server") -> None:
        self._lock = threading.Lock()
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._sel = selectors.DefaultSelector()
        self._sel.register(self._wake_r, selectors.EVENT_READ, None)
        self._handlers: dict[int, list] = {}     # fd -> [reader, writer]
        self._calls: collections.deque = collections.deque()
        self._timers: list = []
        self._seq = itertools.count()
        self._closed = False
        self.errors: list[BaseException] = []
        # how late timers ran: the worst, and (monotonic time, seconds late) of each
        # run more than LATE_S late -- a twin that stalls shows here, not as a radio fault
        self.max_lateness_s = 0.0
        self.late: collections.deque = collections.deque(maxlen=1000)
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    LATE_S = 0.1

    def timer_count(self) -> int:
        return len(self._timers)

    def in_loop(self) -> bool:
        return threading.current_thread() is self._thread

    def _wake(self) -> None:
        try:
            os.write(self._wake_w, b"x")
        except OSError:
            pass

    def call_soon(self, fn: Callable[[], None]) -> None:
        self._calls.append(fn)
        if not self.in_loop():
            self._wake()

    def call_at(self, t: float, fn: Callable[[], None]) -> None:
        with self._lock:
            heapq.heappush(self._timers, (t, next(self._seq), fn))
        if not self.in_loop():
            self._wake()

    def set_reader(self, fd: int, cb: Callable[[], None] | None) -> None:
        self._set(fd, 0, cb)

    def set_writer(self, fd: int, cb: Callable[[], None] | None) -> None:
        self._set(fd, 1, cb)

    def _set(self, fd: int, which: int, cb) -> None:
        if not self.in_loop():
            self.call_soon(lambda: self._set(fd, which, cb))
            return
        h = self._handlers.setdefault(fd, [None, None])
        h[which] = cb
        mask = (selectors.EVENT_READ if h[0] else 0) | (selectors.EVENT_WRITE if h[1] else 0)
        registered = fd in self._sel.get_map()
        try:
            if not mask:
                self._handlers.pop(fd, None)
                if registered:
                    self._sel.unregister(fd)
            elif registered:
                self._sel.modify(fd, mask, h)
            else:
                self._sel.register(fd, mask, h)
        except (OSError, ValueError, KeyError) as e:
            self.errors.append(e)

    def _run(self) -> None:
        while not self._closed:
            with self._lock:
                timeout = (max(0.0, self._timers[0][0] - time.monotonic())
                           if self._timers else None)
            try:
                events = self._sel.select(timeout)
            except OSError:
                events = []
                time.sleep(0.001)
            for key, mask in events:
                if key.data is None:
                    try:
                        while os.read(self._wake_r, 4096):
                            pass
                    except OSError:
                        pass
            while self._calls:
                self._guard(self._calls.popleft())
            if self._timers:
                now = time.monotonic()
                due = []
                with self._lock:
                    while self._timers and self._timers[0][0] <= now:
                        due.append(heapq.heappop(self._timers))
                if due:
                    late = now - due[0][0]
                    if late > self.max_lateness_s:
                        self.max_lateness_s = late
                    if late > self.LATE_S:
                        self.late.append((now, late))
                for _, _, fn in due:
                    self._guard(fn)
            for key, mask in events:
                h = key.data
                if h is None:
                    continue
                if mask & selectors.EVENT_READ and h[0] is not None:
                    self._guard(h[0])
                if mask & selectors.EVENT_WRITE and h[1] is not None:
                    self._guard(h[1])

    def _guard(self, fn) -> None:
        try:
            fn()
        except Exception as e:  # keep serving the other robots
            self.errors.append(e)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._wake()
        if not self.in_loop():
            self._thread.join(2.0)
        self._sel.close()
        os.close(self._wake_r)
        os.close(self._wake_w)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
