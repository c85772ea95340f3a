"""The link's layers apart: a link over the test seam (MockTransport), named
transports and dialects, and the WiFi "applied" evidence as a pure function."""
from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil import epuck_codec as C
from hil.epuck_codec import text as codec_text
from hil.epuck_link import LOOPBACK_URL, EpuckLink, MockTransport, open_link
from hil.link_dialects import EpuckProtocol, check_protocol
from hil.link_evidence import MIN_STEPS, STILL_SPAN_S, AppliedEvidence
from hil.link_state import IoMode, LinkOptions
from hil.link_transport import TransportKind, transport_kind


class TextRobot:
    """A handler for MockTransport: SerCom text D / S / b."""

    def __init__(self):
        self.speeds = (0, 0)
        self.heard: list[bytes] = []

    def __call__(self, data: bytes) -> bytes:
        out = b""
        for line in data.split(b"\r"):
            if not line:
                continue
            self.heard.append(line)
            cmd = codec_text._parse_text_command(line)
            if isinstance(cmd, C.SetSpeed):
                self.speeds = (cmd.left, cmd.right)
                out += b"d\r\n"
            elif isinstance(cmd, C.Stop):
                self.speeds = (0, 0)
                out += b"s\r\n"
            elif isinstance(cmd, C.GetBattery):
                out += b"b,3400\r\n"
        return out


@pytest.mark.parametrize("io", [IoMode.THREAD, IoMode.HUB])
def test_a_link_over_the_mock_transport(no_leaks, io):
    robot = TextRobot()
    ports: list[MockTransport] = []

    def connect():
        ports.append(MockTransport(robot))
        return ports[-1]
    link = EpuckLink("m0", EpuckProtocol.TEXT, connect, io=io, keepalive_s=None)
    try:
        assert link.wait_connected(2.0)
        assert robot.heard[0] == b"S"                        # the handshake is a stop
        assert link.wait_acked(link.command_speeds(120, -80), 1.0)
        assert robot.speeds == (120, -80) and link.health()["last_speeds"] == (120, -80)
    finally:
        link.close()
    assert robot.heard[-1] == b"S" and robot.speeds == (0, 0)   # close() stops first
    assert ports[0].closed and link.state == "closed"


def test_transports_and_dialects_are_named():
    assert transport_kind("/dev/rfcomm0") is TransportKind.DEVICE
    assert transport_kind("socket://127.0.0.1:1000") is TransportKind.SOCKET
    assert transport_kind("rfc2217://host:1") is TransportKind.PYSERIAL_URL
    assert transport_kind(LOOPBACK_URL) is TransportKind.LOOPBACK
    # the shared hub only for ports with a descriptor to select on
    assert LinkOptions.resolve("epuck1-text", "/dev/rfcomm0").io is IoMode.HUB
    assert LinkOptions.resolve("epuck1-text", "rfc2217://host:1").io is IoMode.THREAD
    assert LinkOptions.resolve("epuck1-text", LOOPBACK_URL).io is IoMode.THREAD
    assert check_protocol("epuck2-wifi") is EpuckProtocol.EPUCK2_WIFI == "epuck2-wifi"
    with pytest.raises(ValueError, match="unknown e-puck protocol"):
        check_protocol("epuck3")
    with pytest.raises(ValueError, match="needs robot"):
        open_link(LOOPBACK_URL, "epuck1-text", "x")
    with pytest.raises(ValueError, match="confirm must be"):
        LinkOptions.resolve("epuck2-wifi", confirm="maybe")


# ------------------------------------------------------------- evidence
def test_a_burst_without_motion_shows_nothing():
    ev = AppliedEvidence(-300, -300)            # reversal; the robot still drives +300
    assert not any(ev.add(1.0, (100 + 3 * k, 100 + 3 * k)) for k in range(10))   # one read


def test_a_stop_needs_stillness_over_distinct_receive_times():
    ev = AppliedEvidence(0, 0)
    assert not any(ev.add(1.0, (50, 50)) for _ in range(8))         # a repeated buffer, one read
    assert not ev.add(1.0 + STILL_SPAN_S / 2, (50, 50))
    assert ev.add(1.0 + STILL_SPAN_S, (50, 50))


def test_turning_counters_show_across_the_int16_wrap():
    ev = AppliedEvidence(500, -500)
    assert not ev.add(0.0, (32766, -32767))
    assert ev.add(0.0, (C.wrap_int16(32766 + MIN_STEPS), C.wrap_int16(-32767 - MIN_STEPS)))


@settings(max_examples=200, deadline=None, derandomize=True)
@given(st.lists(st.tuples(st.integers(0, 3), st.integers(0, 40)), min_size=1, max_size=60),
       st.integers(-32768, 32767), st.integers(30, 1100))
def test_counters_moving_against_the_command_never_show_it(steps, start, speed):
    """Whatever the bursts and repeats, a wheel that only ever moves the
    other way (or not at all while commanded) is never shown applied."""
    ev = AppliedEvidence(speed, -speed)
    t, pos = 0.0, start
    for gap, d in steps:
        t += gap * 0.01
        pos -= d                                # left moves backwards, right forwards
        assert not ev.add(t, (C.wrap_int16(pos), C.wrap_int16(-pos)))
