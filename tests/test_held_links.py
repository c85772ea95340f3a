"""The server's held links (hil/held_links.py): concurrent e-stops are one stop
sweep.  A link over the test seam (a MockTransport whose robot holds back its
stop acknowledgement until the test delivers it)."""
from __future__ import annotations

import time

from hil import epuck_codec as C
from hil.epuck_codec.text import _parse_text_command
from hil.epuck_link import EpuckLink, LinkGroup, MockTransport
from hil.held_links import HeldLinks
from hil.link_dialects import EpuckProtocol
from hil.link_state import IoMode


class SlowAckRobot:
    """SerCom text: answers a drive at once; a stop's ``s`` only when the test delivers it
    (while ``hold`` is set), as a robot whose radio is slow to answer."""

    def __init__(self):
        self.hold = False
        self.stops = 0

    def __call__(self, data: bytes) -> bytes:
        out = b""
        for line in data.split(b"\r"):
            cmd = _parse_text_command(line) if line else None
            if isinstance(cmd, C.Stop):
                self.stops += 1
                out += b"" if self.hold else b"s\r\n"
            elif isinstance(cmd, C.SetSpeed):
                out += b"d\r\n"
        return out


class Port(MockTransport):
    def deliver(self, data: bytes) -> None:
        self._rx += data


def _wait(pred, timeout_s=3.0):
    deadline = time.monotonic() + timeout_s
    while not pred():
        assert time.monotonic() < deadline, "condition not reached"
        time.sleep(0.005)


def _held_link():
    robot, ports = SlowAckRobot(), []

    def connect():
        ports.append(Port(robot))
        return ports[-1]
    link = EpuckLink("m0", EpuckProtocol.TEXT, connect, io=IoMode.THREAD, keepalive_s=None, timeout_s=30.0,
                     command_ttl_s=None)
    held = HeldLinks(lambda: None)
    held.group = LinkGroup([link])
    assert link.wait_connected(2.0)
    return robot, ports, link, held


def test_estops_while_a_stop_is_on_its_way_join_it():
    robot, ports, link, held = _held_link()
    try:
        robot.hold = True
        first = robot.stops
        assert held.estop() == ["m0"]
        _wait(lambda: robot.stops == first + 1)          # the sweep's stop is on the wire, not acknowledged
        seq = link.st.seq
        for _ in range(50):                              # a storm meanwhile: one sweep
            assert held.estop() == ["m0"]
        assert link.st.seq == seq and robot.stops == first + 1
        assert link.estopped and held.estops == 51
        ports[-1].deliver(b"s\r\n")                      # acknowledged: the sweep is over
        assert link.wait_acked(seq, 2.0)
        held.estop()                                     # the next e-stop sends its own stop
        assert link.st.seq == seq + 1
        _wait(lambda: robot.stops == first + 2)
    finally:
        robot.hold = False
        link.close()


def test_an_estop_after_the_latch_was_released_sends_its_own_stop():
    """A lease released the latch (a trial may drive again): an e-stop then is
    never folded into the earlier, unacknowledged stop."""
    robot, ports, link, held = _held_link()
    try:
        robot.hold = True
        held.estop()
        _wait(lambda: link.st.pending is None)           # taken by the worker, on the wire
        seq = link.st.seq
        link.release_estop()
        held.estop()
        assert link.st.seq == seq + 1 and link.estopped
    finally:
        robot.hold = False
        link.close()
