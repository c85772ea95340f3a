"""Robot doubles that burst as the firmware does, for the link tests.

* :class:`BurstyWifiRobot`: an e-puck2 on WiFi as ``socket_e-puck2.c`` is: a
  TCP server on 127.0.0.1 that sets no TCP_NODELAY, sends a packet on every
  loop of its socket task from the moment a client connects (0x03 empty until
  the first request, then 0x02 sensors), and here also *coalesces* ``burst``
  loops' packets into one ``send`` (what Nagle and the WiFi driver do to a
  real robot's stream) and *repeats* the sensor buffer: the buffer the ESP32
  sends is refreshed only every ``repeat`` loops, between refreshes the same
  bytes (identical step counters) go out again.
* :class:`SlowAckBtRobot`: an e-puck1 over Bluetooth on a real pty whose
  radio stalls: a reply waits a seeded 250-650 ms and the replies queued
  meanwhile go out with it in one burst (in order, as RFCOMM delivers them);
  it records how long each reply waited.

* :class:`LoggedWheels`: a wheel port that only records the speeds it is set
  to (the twin's fast-path tests compare them with the firmware's).

Both robots can go *deaf* (``deaf = True``): requests are read and logged but not
applied (a command lost on the radio), while the stream goes on.
"""
from __future__ import annotations

import os
import random
import select
import socket
import threading
import time

from hil import epuck_codec as C
from sim_fallback.virtual_epuck import IdealWheels


class BurstyWifiRobot:
    def __init__(self, *, period_s: float = 0.01, burst: int = 5, repeat: int = 1) -> None:
        self.period_s, self.burst, self.repeat = period_s, burst, repeat
        self.wheels = IdealWheels()
        self.speeds = (0, 0)
        self.deaf = False
        self.requests: list[tuple[float, C.WifiRequest]] = []
        self.sends: list[int] = []           # packets per send() call
        self._srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._srv.bind(("127.0.0.1", 0))
        self._srv.listen(1)
        self.url = f"socket://127.0.0.1:{self._srv.getsockname()[1]}"
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="bursty-wifi-robot", daemon=True)
        self._thread.start()

    def _steps(self) -> tuple[int, int]:
        sl, sr = self.wheels.wheel_steps()
        return C.wrap_int16(int(sl)), C.wrap_int16(int(sr))

    def _serve(self) -> None:
        while not self._stop.is_set():
            r, _, _ = select.select([self._srv], [], [], 0.02)
            if not r:
                continue
            conn, _ = self._srv.accept()
            # the firmware's socket has Nagle on (no TCP_NODELAY)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 0)
            try:
                self._session(conn)
            except OSError:
                pass
            finally:
                conn.close()

    def _session(self, conn: socket.socket) -> None:
        parser = C.WifiRequestParser()
        streaming = False
        buffer = b""
        out = bytearray()
        k = 0
        nxt = time.monotonic()
        while not self._stop.is_set():
            r, _, _ = select.select([conn], [], [], max(0.0, nxt - time.monotonic()))
            if r:
                data = conn.recv(4096)
                if not data:
                    return
                for req in parser.feed(data):
                    self.requests.append((time.monotonic(), req))
                    streaming = True
                    if not self.deaf:
                        a = req.actuators
                        self.speeds = (a.left, a.right)
                        self.wheels.set_wheel_speeds(a.left, a.right)
                continue
            nxt += self.period_s
            if not streaming:
                out += C.encode_wifi_reply(C.Empty())
            else:
                if k % self.repeat == 0 or not buffer:   # the ESP32's buffer refreshed
                    buffer = C.encode_wifi_reply(C.SensorPacket(steps=self._steps(), selector=15))
                out += buffer
            k += 1
            if k % self.burst == 0:                      # one send for several loops
                conn.sendall(bytes(out))
                self.sends.append(self.burst)
                out.clear()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self._srv.close()


class SlowAckBtRobot:
    """e-puck1 text firmware (D, S, b) on the master side of a pty behind a
    bursty Bluetooth radio: the firmware answers at once, but the radio holds
    the robot -> PC direction: the first reply after a quiet spell waits a
    seeded uniform ``delay_s`` (250-650 ms), and every reply queued meanwhile
    goes out with it, in one write, in order (RFCOMM keeps order).  Records
    how long each reply waited (request read -> reply written)."""

    def __init__(self, *, delay_s=(0.25, 0.65), seed: int = 23) -> None:
        import tty
        self.master, self.slave = os.openpty()
        self.path = os.ttyname(self.slave)
        tty.setraw(self.master)
        tty.setraw(self.slave)
        self.delay_s = delay_s
        self.rng = random.Random(seed)
        self.deaf = False
        self.speeds = (0, 0)
        self.ack_delays: list[float] = []     # request read -> reply written, per reply
        self._queue: list[tuple[float, bytes]] = []   # (read at, reply)
        self._hold_end: float | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="slow-ack-robot", daemon=True)
        self._thread.start()

    def _reply(self, line: bytes) -> bytes | None:
        if line.startswith(b"D"):
            try:
                _, l, r = line.split(b",")
                self.speeds = (int(l), int(r))
            except ValueError:
                return b"z,Command not found\r\n"
            return b"d\r\n"
        if line.startswith(b"S"):
            self.speeds = (0, 0)
            return b"s\r\n"
        if line.startswith(b"b"):
            return b"b,3500\r\n"
        return b"z,Command not found\r\n" if line else None

    def _flush(self) -> None:
        # the clock is read before the write: read after it, a preemption between
        # the two (tens of ms on a loaded machine) counted as radio hold, and the
        # robot's hold came out longer than the link's whole latency (CI, 2026-12-24)
        now = time.monotonic()
        os.write(self.master, b"".join(rep for _, rep in self._queue))
        self.ack_delays += [now - t for t, _ in self._queue]
        self._queue.clear()
        self._hold_end = None

    def _run(self) -> None:
        buf = b""
        while not self._stop.is_set():
            now = time.monotonic()
            if self._hold_end is not None and now >= self._hold_end:
                self._flush()
            wait = 0.02 if self._hold_end is None else max(0.0, min(0.02, self._hold_end - now))
            r, _, _ = select.select([self.master], [], [], wait)
            if not r:
                continue
            try:
                data = os.read(self.master, 4096)
            except OSError:
                return
            buf += data
            while b"\r" in buf:
                line, buf = buf.split(b"\r", 1)
                t_read = time.monotonic()
                if self.deaf:
                    continue
                rep = self._reply(line.strip())
                if rep is None:
                    continue
                if self._hold_end is None:            # the radio stalls from here
                    self._hold_end = t_read + self.rng.uniform(*self.delay_s)
                self._queue.append((t_read, rep))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        os.close(self.master)
        os.close(self.slave)


class LoggedWheels:
    """A wheel port that records every ``set_wheel_speeds`` and never turns."""

    def __init__(self) -> None:
        self.log: list[tuple[float, float]] = []

    def set_wheel_speeds(self, left, right):
        self.log.append((left, right))

    def wheel_steps(self):
        return (0.0, 0.0)
