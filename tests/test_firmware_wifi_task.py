"""The ESP32 WiFi socket task (sim_fallback.wifi_firmware), loop by loop, without
sockets: what socket_e-puck2.c does with what its receive buffer holds."""
from __future__ import annotations

import struct

from hil import epuck_codec as C
from sim_fallback.virtual_epuck import IdealWheels, VirtualEpuck
from sim_fallback.wifi_firmware import FLUSH_AT, REQUEST_SIZE, WifiSocketTask


def req(left, request=2, tag=0x80) -> bytes:
    return bytes([tag, request, 0]) + struct.pack("<hh", left, -left) + bytes(14)


def task():
    robot = VirtualEpuck(IdealWheels(), protocol="epuck2-wifi")
    return WifiSocketTask(robot), robot


def cycle(t):
    """One read loop and one send loop."""
    assert t.loop() == []
    return t.loop()


def test_reading_and_sending_alternate_and_tag_and_body_are_two_sends():
    t, robot = task()
    assert cycle(t) == []                                   # nothing before a valid command (:182)
    t.feed(req(100))
    sends = cycle(t)
    assert [len(s) for s in sends] == [1, C.WIFI_SENSORS_SIZE] and sends[0] == b"\x02"
    assert robot.speeds == (100, -100)
    assert [len(s) for s in cycle(t)] == [1, C.WIFI_SENSORS_SIZE]     # no new command: it streams on


def test_image_then_sensors_one_loop_later():
    t, _ = task()
    t.feed(req(0, request=3))
    assert t.loop() == []
    img = t.loop()
    assert img[0] == b"\x01" and len(img[1]) == C.WIFI_IMAGE_SIZE
    sens = t.loop()                                         # state 5 right after the image (:229-231)
    assert sens[0] == b"\x02"


def test_flush_keeps_a_trailing_partial_command_and_completes_it():
    """:149-162: 105+ bytes waiting and not a whole number of commands: every
    whole command is thrown away, the partial newest one is kept, and the
    blocking recv(MSG_WAITALL) completes it when its rest arrives."""
    t, robot = task()
    t.feed(req(10))
    cycle(t)
    stale = b"".join(req(20 + k) for k in range(5))
    newest = req(77)
    t.feed(stale + newest[:9])
    assert len(t.rx) >= FLUSH_AT
    assert t.loop() == [] and t.blocked                     # waiting for the newest one's rest
    assert robot.speeds == (10, -10)
    assert t.feed(newest[9:])                               # MSG_WAITALL returns: applied at once
    assert robot.speeds == (77, -77)
    assert t.dropped == 5
    lefts = [c.actuators.left for _, c in robot.history]
    assert lefts == [10, 77]


def test_a_whole_multiple_keeps_only_the_last_command():
    t, robot = task()
    t.feed(req(10))
    cycle(t)
    t.feed(b"".join(req(30 + k) for k in range(6)))
    cycle(t)
    assert robot.speeds == (35, -35) and t.dropped == 5


def test_split_first_command_is_consumed_but_not_valid():
    t, robot = task()
    t.feed(req(90)[:8])
    t.loop()
    assert t.blocked
    t.feed(req(90)[8:])
    assert not t.valid and robot.speeds == (0, 0)
    assert cycle(t) == [] and cycle(t) == []                # still silent
    t.feed(req(40))                                         # a whole valid one: now it serves
    assert cycle(t)[0] == b"\x02" and robot.speeds == (40, -40)


def test_a_command_with_another_tag_counts_once_the_connection_is_valid():
    t, robot = task()
    t.feed(req(5, tag=0x00))
    t.loop()                                   # read 21 bytes, tag wrong: WAITALL for 0 more
    assert not t.valid and robot.speeds == (0, 0)
    t.feed(req(6))
    cycle(t)
    t.feed(req(-50, tag=0x13))
    cycle(t)
    assert robot.speeds == (-50, 50)                        # :174-178 copies it without a check


def test_peer_close_after_valid_gives_the_connection_up_before_valid_wedges():
    t, _ = task()
    t.feed(req(1))
    cycle(t)
    t.peer_closed()
    assert t.loop() == []                                   # recv() 0: re-applies, next send fails
    assert t.loop() is None
    t2, _ = task()
    t2.peer_closed()
    t2.loop()
    assert t2.wedged and cycle(t2) == []
    assert REQUEST_SIZE == 21
