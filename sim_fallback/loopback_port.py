"""The in-process "cable" to a virtual robot (``robot.open_loopback()``): its
``write`` runs the firmware synchronously, so a lockstep trial in simulated
time is deterministic."""
from __future__ import annotations

import errno
import threading
import time
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from sim_fallback.virtual_epuck import VirtualEpuck


class LoopbackPort:
    """In-process transport to a :class:`VirtualEpuck` (the PC side's port).

    ``write`` runs the firmware synchronously and queues its answer, so in a
    lockstep trial everything a command does has happened when ``write``
    returns.  Implements the link's transport interface: ``write(data)``,
    ``read(timeout_s) -> bytes``, ``discard_input()``, ``close()``.
    """

    def __init__(self, robot: VirtualEpuck) -> None:
        self._robot = robot
        # the condition's own lock: taken directly where nobody waits or is woken
        self._mutex = threading.Lock()
        self._cv = threading.Condition(self._mutex)
        self._rx = bytearray()
        self._delayed: list[tuple[float, bytes]] = []
        self._readers = 0                # threads waiting in read(): only they need a notify
        self._closed = False
        self._next_stream_t = None       # e-puck2 WiFi: when the next streamed packet is due
        robot._attach(self)
        robot.wifi_streaming = False     # a new connection: the socket task waits for a request
        # no banner: the robot booted before this cable was plugged in

    # robot -> PC
    def send_unsolicited(self, data: bytes) -> None:
        if not data or not self._robot.link_up:
            return
        self._queue(bytes(data))

    def _queue(self, data: bytes) -> None:
        """Bytes the robot sends (now, or after its reply delay)."""
        with self._mutex:                # (notify_all needs only the lock held)
            d = self._robot.reply_delay_s
            if d > 0:
                self._delayed.append((time.monotonic() + d, data))
            else:
                self._rx += data
            if self._readers:
                self._cv.notify_all()

    def link_changed(self, up: bool) -> None:
        if not up:
            with self._cv:
                self._delayed.clear()

    # PC side
    def write(self, data: bytes) -> None:
        if self._closed:
            raise OSError(errno.EBADF, "loopback port is closed")
        robot = self._robot
        if not robot.link_up:
            return                       # out of range: bytes vanish
        out = robot.receive(data if type(data) is bytes else bytes(data))
        if out and robot.link_up:        # send_unsolicited(out): out is bytes already
            self._queue(out)
        if robot.wifi_streaming and self._next_stream_t is None:
            self._next_stream_t = time.monotonic()

    def _stream(self) -> None:
        # WiFi streaming without a thread: packets "sent" up to now are made
        # when the PC side looks (caller holds self._cv)
        t = self._next_stream_t
        if t is None or not self._robot.link_up:
            return
        now = time.monotonic()
        period = self._robot.radio.wifi_period_s
        if t <= now:
            self._rx += self._robot.wifi_packet()
            self._next_stream_t = max(t + period, now - period)

    def _release(self) -> None:
        if not self._delayed:
            return
        now = time.monotonic()
        keep = []
        for t, d in self._delayed:
            if t <= now:
                self._rx += d
            else:
                keep.append((t, d))
        self._delayed = keep

    def read(self, timeout_s: float) -> bytes:
        t0 = time.monotonic() if timeout_s > 0 else None     # (no wait: no deadline to keep)
        with self._mutex:                # the first pass of the loop below, without the condition
            if self._closed:
                raise OSError(errno.EBADF, "loopback port is closed")
            if self._delayed:
                self._release()
            if self._next_stream_t is not None:
                self._stream()
            if self._rx:
                out = bytes(self._rx)
                self._rx.clear()
                return out
            if t0 is None or t0 + timeout_s - time.monotonic() <= 0:
                return b""
        return self._wait(t0 + timeout_s)

    def _wait(self, deadline: float) -> bytes:
        with self._cv:
            while True:
                if self._closed:
                    raise OSError(errno.EBADF, "loopback port is closed")
                self._release()
                self._stream()
                if self._rx:
                    out = bytes(self._rx)
                    self._rx.clear()
                    return out
                left = deadline - time.monotonic()
                if left <= 0:
                    return b""
                if self._delayed:
                    left = min(left, max(0.0, min(t for t, _ in self._delayed) - time.monotonic()))
                if self._next_stream_t is not None:
                    left = min(left, max(0.0, self._next_stream_t - time.monotonic()))
                self._readers += 1
                try:
                    self._cv.wait(left)
                finally:
                    self._readers -= 1

    def discard_input(self) -> int:
        with self._mutex:
            if self._delayed:
                self._release()
            if self._next_stream_t is not None:
                self._stream()
            n = len(self._rx)
            if n:
                self._rx.clear()
            return n

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify_all()
        self._robot._detach(self)
