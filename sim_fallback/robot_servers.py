"""The pty and TCP servers a virtual robot is reached through, as a lab robot is
(``serve_pty`` / ``serve_tcp`` in :mod:`sim_fallback.virtual_epuck` make them):
radio timing in both directions, output buffering, the e-puck2 WiFi sensor
stream and socket task, link faults.  They run on a
:class:`~sim_fallback.server_loop.ServerLoop`."""
from __future__ import annotations

import collections
import os
import socket
import threading
import time
import tty
from typing import TYPE_CHECKING

from sim_fallback.server_loop import ServerLoop
from sim_fallback.wifi_firmware import WifiSocketTask

if TYPE_CHECKING:
    from sim_fallback.virtual_epuck import VirtualEpuck


class _StreamEndpoint:
    """Common output path of the pty and TCP servers: radio timing, buffering,
    the e-puck2 WiFi sensor stream."""

    def __init__(self, robot: VirtualEpuck, loop: ServerLoop | None) -> None:
        self.robot = robot
        self._own_loop = loop is None
        self.loop = loop or ServerLoop(f"virtual-epuck-{robot.name}")
        self._out = bytearray()
        self._out_fd: int | None = None
        self._writer_on = False
        self.closed = False
        radio = robot.radio
        self._up, self._down = radio.link(robot.name)        # PC -> robot, robot -> PC
        self._gen = 0                  # bumped when the link drops: in-flight bytes vanish
        self._streaming = False
        self.write_sizes: collections.deque = collections.deque(maxlen=10_000)   # robot-side send() sizes

    def send_unsolicited(self, data: bytes) -> None:
        self._send(data)

    def _send(self, data: bytes, at: float | None = None) -> None:
        if not data or not self.robot.link_up:
            return
        d = self.robot.reply_delay_s
        radio = self.robot.radio
        if radio.ideal and d <= 0 and at is None:
            if self.loop.in_loop():
                self._enqueue(data)
            else:
                self.loop.call_soon(lambda: self._enqueue(data))
            return
        now = time.monotonic() if at is None else at
        gen = self._gen
        for t, piece in self._down.schedule(now + max(0.0, d), data):
            self.loop.call_at(t, lambda p=piece: self._enqueue(p, gen))

    def _enqueue(self, data: bytes, gen: int | None = None) -> None:
        # loop thread only
        if self.closed or self._out_fd is None or not self.robot.link_up:
            return
        if gen is not None and gen != self._gen:
            return
        self.write_sizes.append(len(data))
        self._out += data
        self._flush()

    def _flush(self) -> None:
        fd = self._out_fd
        if fd is None:
            self._out.clear()
            return
        try:
            while self._out:
                n = self._write(fd, bytes(self._out))
                del self._out[:n]
        except (BlockingIOError, InterruptedError):
            pass
        except OSError:
            self._out.clear()
            self._on_write_error()
        want = bool(self._out) and self._out_fd == fd
        if want != self._writer_on:
            self._writer_on = want
            self.loop.set_writer(fd, self._flush if want else None)

    def _handle_input(self, data: bytes) -> None:
        if not self.robot.link_up:
            return
        if self.robot.radio.ideal:
            self._receive(data)
            return
        gen = self._gen
        for t, piece in self._up.schedule(time.monotonic(), data):
            self.loop.call_at(t, lambda p=piece: self._receive(p, gen))

    def _receive(self, data: bytes, gen: int | None = None) -> None:
        if not self.robot.link_up or self.closed or (gen is not None and gen != self._gen):
            return
        self._send(self.robot.receive(data))
        if self.robot.wifi_streaming and not self._streaming:
            self._streaming = True
            self.loop.call_at(time.monotonic() + self._down.wifi_period(), self._stream_tick)

    def _stream_tick(self) -> None:
        """One loop of the WiFi socket task: each packet as two send() calls
        (tag, then body), then sleep one period."""
        if self.closed or self._out_fd is None or not self.robot.wifi_streaming:
            self._streaming = False
            return
        if self.robot.link_up:
            now = time.monotonic()
            gap = self.robot.radio.wifi_tag_gap_s
            for pkt in self.robot.wifi_packets():
                if self.robot.radio.ideal and gap <= 0:
                    self._enqueue(pkt[:1])
                    self._enqueue(pkt[1:])
                else:
                    self._send(pkt[:1], now)
                    self._send(pkt[1:], now + gap)
                    now += gap
        self.loop.call_at(time.monotonic() + self._down.wifi_period(), self._stream_tick)

    def _link_down(self) -> None:   # loop thread
        self._gen += 1
        self._out.clear()

    def _on_write_error(self) -> None:
        pass

    def close(self) -> None:
        if self.closed:
            return
        done = threading.Event()

        def shut():
            self.closed = True
            self._shutdown()
            done.set()
        self.loop.call_soon(shut)
        done.wait(2.0)
        self.robot._detach(self)
        if self._own_loop:
            self.loop.close()

    def _shutdown(self) -> None:  # loop thread
        raise NotImplementedError

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class PtyServer(_StreamEndpoint):
    """Serve a robot on a pseudo-terminal; open ``path`` like ``/dev/rfcomm0``.

    The slave end is set raw and kept open by the server, so clients may
    close and reopen the path freely (as a reconnecting link does)."""

    def __init__(self, robot: VirtualEpuck, loop: ServerLoop | None = None) -> None:
        super().__init__(robot, loop)
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)
        self.path = os.ttyname(self._slave)
        self._out_fd = self._master
        robot._attach(self)
        self.loop.set_reader(self._master, self._on_readable)
        # no banner: the robot booted long before anyone opens the port

    def __fspath__(self) -> str:
        return self.path

    def __str__(self) -> str:
        return self.path

    @staticmethod
    def _write(fd: int, data: bytes) -> int:
        return os.write(fd, data)

    def _on_readable(self) -> None:
        try:
            data = os.read(self._master, 4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            return
        if data:
            self._handle_input(data)

    def link_changed(self, up: bool) -> None:
        if not up:
            self.loop.call_soon(self._link_down)

    def _shutdown(self) -> None:
        self.loop.set_reader(self._master, None)
        self.loop.set_writer(self._master, None)
        self._writer_on = False
        self._out_fd = None
        for fd in (self._master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass


class TcpServer(_StreamEndpoint):
    """Serve a robot over TCP on a loopback address (``url`` =
    ``socket://HOST:PORT``).  Several WiFi robots can each listen on port 1000
    of their own address (127.0.0.2, 127.0.0.3, ...), as robots on a WiFi
    network each have their own IP.

    An e-puck2 WiFi robot runs :class:`~sim_fallback.wifi_firmware.WifiSocketTask`
    as its firmware does: one client at a time (the next waits in the listen
    backlog), packets only after a valid command, no TCP_NODELAY (``nodelay=True``
    sets it, as the old twin did).  Other protocols over TCP (a test
    convenience, no firmware has it) answer each write, with TCP_NODELAY."""

    def __init__(self, robot: VirtualEpuck, port: int = 0,
                 loop: ServerLoop | None = None, host: str = "127.0.0.1",
                 nodelay: bool | None = None) -> None:
        if not str(host).startswith("127."):
            raise ValueError(f"virtual robots listen on loopback only (127.0.0.0/8), got {host!r}")
        super().__init__(robot, loop)
        self._wifi = robot.framing == "wifi"
        self.nodelay = (not self._wifi) if nodelay is None else bool(nodelay)
        self._listen = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._listen.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._listen.bind((host, port))
        except OSError:
            self._listen.close()
            if self._own_loop:
                self.loop.close()
            raise
        self._listen.listen(1 if self._wifi else 4)       # socket_e-puck2.c:110
        self._listen.setblocking(False)
        self.host = host
        self.port = self._listen.getsockname()[1]
        self.url = f"socket://{host}:{self.port}"
        self._conn: socket.socket | None = None
        self.task: WifiSocketTask | None = None
        self.accepted = 0
        self.tasks: list[WifiSocketTask] = []            # every connection's task (inspection)
        robot._attach(self)
        self.loop.set_reader(self._listen.fileno(), self._on_accept)

    @staticmethod
    def _write(fd: int, data: bytes) -> int:
        return os.write(fd, data)

    def _on_accept(self) -> None:
        if self._wifi and self._conn is not None and self.robot.link_up:
            return                     # the socket task is serving a client: the next waits
        try:
            conn, _ = self._listen.accept()
        except (BlockingIOError, OSError):
            return
        if not self.robot.link_up:
            conn.close()
            return
        self._drop_conn()
        conn.setblocking(False)
        if self.nodelay:
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._conn = conn
        self._out_fd = conn.fileno()
        self.accepted += 1
        self.robot.wifi_streaming = False    # the socket task waits for this client's first request
        self.loop.set_reader(conn.fileno(), self._on_readable)
        if self._wifi:
            self.loop.set_reader(self._listen.fileno(), None)      # accept() only in state 2
            self.task = WifiSocketTask(self.robot, self.robot.wifi_wedge_on_silent_close)
            self.tasks.append(self.task)
            self._schedule_loop(self.task, self._gen)

    # ------------------------------------------------ the WiFi socket task
    def _schedule_loop(self, task, gen) -> None:
        half = self._down.wifi_period() / 2          # a packet every second loop
        self.loop.call_at(time.monotonic() + half, lambda: self._task_loop(task, gen))

    def _task_loop(self, task, gen) -> None:
        if self.closed or task is not self.task or gen != self._gen:
            return
        if not self.robot.link_up:
            self._schedule_loop(task, gen)
            return
        sends = task.loop()
        if sends is None:                             # send() failed: back to accept()
            self._drop_conn()
            return
        now = time.monotonic()
        gap = self.robot.radio.wifi_tag_gap_s
        for k, piece in enumerate(sends):
            if self.robot.radio.ideal and gap <= 0:
                self._enqueue(piece)
            else:
                self._send(piece, now + gap * k)
        self._schedule_loop(task, gen)

    def _on_readable(self) -> None:
        conn = self._conn
        if conn is None:
            return
        try:
            data = conn.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            if self.task is None:
                self._drop_conn()
                return
            self.task.peer_closed()
            self.loop.set_reader(conn.fileno(), None)   # the task finds out by itself
            return
        if self.task is not None:
            self._task_input(data)
        else:
            self._handle_input(data)

    def _task_input(self, data: bytes) -> None:
        if not self.robot.link_up:
            return
        task, gen = self.task, self._gen
        if self.robot.radio.ideal:
            task.feed(data)
            return
        for t, piece in self._up.schedule(time.monotonic(), data):
            self.loop.call_at(t, lambda p=piece: self.task is task and self._gen == gen and task.feed(p))

    def _on_write_error(self) -> None:
        self._drop_conn()

    def _drop_conn(self) -> None:  # loop thread
        conn, self._conn = self._conn, None
        self._gen += 1
        self.task = None
        if conn is not None:
            self.robot.wifi_streaming = False
            self.loop.set_reader(conn.fileno(), None)
            self.loop.set_writer(conn.fileno(), None)
            self._writer_on = False
            self._out_fd = None
            self._out.clear()
            try:
                conn.close()
            except OSError:
                pass
        if self._wifi and not self.closed:
            self.loop.set_reader(self._listen.fileno(), self._on_accept)   # state 2: accept()

    def link_changed(self, up: bool) -> None:
        if not up:
            self.loop.call_soon(self._drop_conn)

    def _shutdown(self) -> None:
        if self.task is not None and self._conn is not None and self.robot.link_up:
            self._drain_task(self.task)
        self._drop_conn()
        self.loop.set_reader(self._listen.fileno(), None)
        self._listen.close()

    def _drain_task(self, task) -> None:
        """The server stops watching, the robot runs on: the commands it has
        received are applied by its next reading loops."""
        try:
            while True:
                data = self._conn.recv(65536)
                if not data:
                    break
                task.feed(data)
        except OSError:
            pass
        for _ in range(8):
            if not task.rx or task.blocked:
                break
            task.state = 3
            task.loop()
