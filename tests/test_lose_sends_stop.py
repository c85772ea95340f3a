"""A link that loses its robot (no reply in time) writes one last stop on the
old port before closing it: the robot may still hear it (lost replies, a
Bluetooth port that cannot be reopened).  Over a real pty."""
from __future__ import annotations

import os
import threading
import time

from hil.epuck_link import EpuckLink, LinkError, SerialTransport


class MuteRobot:
    """The master side of a pty: answers e-puck1 text commands until muted,
    then only listens; records every byte the PC wrote."""

    def __init__(self):
        self.master, self.slave = os.openpty()
        self.path = os.ttyname(self.slave)
        self.received = bytearray()
        self.muted = threading.Event()
        self.mark = 0
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self):
        import select
        buf = b""
        while not self._stop.is_set():
            r, _, _ = select.select([self.master], [], [], 0.02)
            if not r:
                continue
            try:
                data = os.read(self.master, 4096)
            except OSError:
                return
            self.received += data
            buf += data
            while b"\r" in buf:
                line, buf = buf.split(b"\r", 1)
                if not self.muted.is_set() and line[:1] in (b"S", b"D"):
                    os.write(self.master, line[:1].lower() + b"\r\n")

    def mute(self):
        self.mark = len(self.received)
        self.muted.set()

    def after_mute(self) -> bytes:
        return bytes(self.received[self.mark:])

    def close(self):
        self._stop.set()
        self._t.join(1.0)
        os.close(self.master)
        os.close(self.slave)


def test_a_lost_link_writes_a_stop_before_closing_the_port():
    robot = MuteRobot()
    opened = []

    def connect():
        if opened:                       # the port cannot be reopened (robot out of range)
            raise LinkError("cannot open: gone")
        opened.append(SerialTransport(robot.path))
        return opened[-1]
    link = EpuckLink("r0", "epuck1-text", connect, timeout_s=0.1, keepalive_s=None, command_ttl_s=None,
                     backoff_initial_s=5.0, backoff_max_s=5.0)
    try:
        assert link.wait_connected(3.0)
        assert link.wait_acked(link.command_speeds(300, 300), 1.0)
        robot.mute()
        link.command_speeds(400, 400)
        deadline = time.monotonic() + 2.0
        while link.state != "lost" and time.monotonic() < deadline:
            time.sleep(0.005)
        assert link.state == "lost", link.health()
        time.sleep(0.1)
        heard = robot.after_mute()
        assert heard.startswith(b"D,400,400\r"), heard
        assert heard[len(b"D,400,400\r"):] == b"S\r", heard       # the last word on the old port: stop
    finally:
        link.close(timeout_s=2.0)
        robot.close()
