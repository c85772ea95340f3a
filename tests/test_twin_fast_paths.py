"""The robot side's fast paths (issue 25: the fallback loop's link path) give
what the firmware gives, checked against expectations written from the
firmware sources here, not against the twin's own other paths:

* binary ``-D`` / ``-E`` chains split anywhere across writes: the answer
  bytes, the motor commands, the static ``speedl``/``speedr`` and the
  command history are those of Asercom.c:339-364 / Asercom2.c's case 'D';
* the history's entries are the codec's own values (type, fields, equality,
  hash, repr, pickling, frozen), however cheaply the twin makes them;
* the loopback port's lock-only paths still wake a reader waiting in
  ``read`` when the robot sends on its own.
"""
from __future__ import annotations

import dataclasses
import math
import pickle
import struct
import threading
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil import epuck_codec as C
from hil.plain_values import plain_maker
from sim_fallback import sercom_firmware as S
from sim_fallback.virtual_epuck import VirtualEpuck

from firmware_doubles import LoggedWheels


def _int16(v: int) -> int:
    return (v & 0xFFFF) - 0x10000 if v & 0x8000 else v & 0xFFFF


def _motor(v: int, limit: int, quantised: bool) -> float:
    """e_set_speed: int16 clamped to the limit; e-puck1 stepper timer 10000 / floor(10000 / v)."""
    v = max(-limit, min(limit, _int16(v)))
    if quantised and v:
        return math.copysign(10000.0 / math.floor(10000.0 / abs(v)), v)
    return float(v)


_u16 = st.integers(0, 0xFFFF)


@settings(max_examples=150, deadline=None)
@given(st.sampled_from([("epuck1", False), ("epuck1", True), ("epuck2", False)]),
       st.lists(st.tuples(_u16, _u16), min_size=1, max_size=8),
       st.lists(st.integers(0, 7 * 8), max_size=6))
def test_binary_drive_chains_split_anywhere_answer_as_the_firmware(kind, speeds, cuts):
    protocol, quantised = kind
    limit = 1100 if protocol == "epuck2" else 1000
    ticks = iter(range(10_000))
    w = LoggedWheels()
    r = VirtualEpuck(w, protocol=protocol, clock=lambda: float(next(ticks)), banner_at_boot=False,
                     motor_quantisation=quantised)
    # -D l r -E 0, as raw bytes (l, r any 16-bit pattern: the codec would refuse some)
    stream = b"".join(bytes([0x100 - ord("D")]) + struct.pack("<HH", a, b) + bytes([0x100 - ord("E"), 0])
                      for a, b in speeds)
    bounds = sorted({0, len(stream), *(c for c in cuts if c < len(stream))})
    out = b"".join(r.receive(stream[i:j]) for i, j in zip(bounds, bounds[1:]))
    # each -E answers the static speedl/speedr as two little-endian 16-bit words, at the 0x00
    assert out == b"".join(struct.pack("<HH", a, b) for a, b in speeds)
    assert w.log[0] == (0.0, 0.0)                      # the motors stopped at boot
    assert w.log[1:] == [(_motor(a, limit, quantised), _motor(b, limit, quantised)) for a, b in speeds]
    a, b = speeds[-1]
    assert r.speeds == (max(-limit, min(limit, _int16(a))), max(-limit, min(limit, _int16(b))))
    # speedl/speedr: int (16-bit) on the dsPIC, 0..65535 from the STM32's unsigned shifts
    assert r.raw_speeds == ((a, b) if protocol == "epuck2" else (_int16(a), _int16(b)))
    want = []
    for a, b in speeds:
        want += [C.SetSpeed(_int16(a), _int16(b)), C.GetSpeed()]
    hist = list(r.history)
    assert [c for _, c in hist] == want
    assert [type(c) for _, c in hist] == [type(c) for c in want]
    assert [t for t, _ in hist] == [float(k) for k in range(len(want))]     # one clock() per command
    assert not r._firmware.in_chain


def test_a_chain_then_text_and_other_opcodes_as_the_firmware():
    w = LoggedWheels()
    r = VirtualEpuck(w, protocol="epuck1", clock=lambda: 0.0, banner_at_boot=False, motor_quantisation=False)
    chain = (bytes([0x100 - ord("D")]) + struct.pack("<hh", -300, 200)
             + bytes([0x01])                                   # no such opcode: ignored (default:)
             + bytes([0x100 - ord("Q"), 0x100 - ord("E"), 0x100 - ord("b"), 0]))
    out = r.receive(chain + b"E\r")
    assert out == struct.pack("<hhHHH", 0, 0, 0xFFFF & -300, 200, r.battery_raw) + b"e,-300,200\r\n"
    assert [c for _, c in r.history] == [C.SetSpeed(-300, 200), C.GetSteps(), C.GetSpeed(), C.GetBattery(),
                                         C.GetSpeed()]
    assert w.log == [(0.0, 0.0), (-300.0, 200.0)]


@pytest.mark.parametrize("left,right", [(0, 0), (-32768, 32767), (1000, -1000), (12, -7)])
def test_history_values_are_the_codecs_values(left, right):
    r = VirtualEpuck(LoggedWheels(), protocol="epuck1", clock=lambda: 0.0, banner_at_boot=False)
    r.receive(C.encode_binary_chain([C.SetSpeed(left, right), C.GetSpeed()]))
    (_, got), (_, got_e) = list(r.history)
    want = C.SetSpeed(left, right)
    assert type(got) is C.SetSpeed and got == want and hash(got) == hash(want) and repr(got) == repr(want)
    assert vars(got) == vars(want) and list(vars(got)) == list(vars(want))
    assert dataclasses.astuple(got) == (left, right) and dataclasses.asdict(got) == dataclasses.asdict(want)
    assert pickle.loads(pickle.dumps(got)) == want
    with pytest.raises(dataclasses.FrozenInstanceError):
        got.left = 1
    assert type(got_e) is C.GetSpeed and got_e == C.GetSpeed() and hash(got_e) == hash(C.GetSpeed())
    with pytest.raises(dataclasses.FrozenInstanceError):
        got_e.x = 1


def test_the_cheap_maker_falls_back_to_the_constructor_for_other_classes():
    @dataclasses.dataclass(frozen=True)
    class Checked:
        left: int
        right: int

        def __post_init__(self):
            raise ValueError("checked")

    @dataclasses.dataclass(frozen=True)
    class Named:
        a: int
        b: int

    assert plain_maker(Checked) is Checked
    made = plain_maker(Named)(1, 2)                 # any plain frozen dataclass: the same value
    assert plain_maker(Named) is not Named and made == Named(1, 2) and repr(made) == repr(Named(1, 2))
    with pytest.raises(dataclasses.FrozenInstanceError):
        made.a = 3
    assert plain_maker(C.SetSpeed) is not C.SetSpeed and plain_maker(C.SetSpeed)(3, -4) == C.SetSpeed(3, -4)


def test_a_reader_waiting_on_the_loopback_is_woken_by_unsolicited_bytes(no_leaks):
    r = VirtualEpuck(LoggedWheels(), protocol="epuck1", banner_at_boot=False)
    port = r.open_loopback()
    try:
        got = []
        reader = threading.Thread(target=lambda: got.append(port.read(60.0)), daemon=True)
        reader.start()
        t0 = time.monotonic()
        while not port._readers and time.monotonic() - t0 < 10.0:
            time.sleep(0.001)
        assert port._readers == 1                       # it waits in the condition
        r.inject_garbage(b"\x05\x06")                   # the robot sends on its own
        reader.join(20.0)                               # woken, not at its 60 s timeout
        assert not reader.is_alive() and got == [b"\x05\x06"]
        port.write(b"D,5,5\r")
        assert port.discard_input() == 3 and port.read(0) == b""
    finally:
        port.close()


def test_plain_fields_only_for_classes_whose_init_just_stores_the_fields():
    from typing import ClassVar

    from hil.model import BodyPose
    from hil.plain_values import plain_fields

    assert plain_fields(C.SetSpeed) == ("left", "right")
    assert plain_fields(BodyPose) == ("x", "y", "yaw", "valid")

    @dataclasses.dataclass(frozen=True)
    class Post:
        a: int

        def __post_init__(self):
            pass

    @dataclasses.dataclass(frozen=True)
    class Factory:
        a: list = dataclasses.field(default_factory=list)

    @dataclasses.dataclass(frozen=True)
    class Own:
        a: int

        def __init__(self, a):
            object.__setattr__(self, "a", a * 2)

    Class = dataclasses.make_dataclass("Class", [("a", int), ("k", ClassVar[int], 3)], frozen=True)

    @dataclasses.dataclass(frozen=True)
    class NoInit:
        a: int = dataclasses.field(default=1, init=False)

    @dataclasses.dataclass
    class Mutable:
        a: int

    @dataclasses.dataclass(frozen=True, slots=True)
    class Slots:
        a: int

    for cls in (Post, Factory, Own, Class, NoInit, Mutable, Slots, int):
        assert plain_fields(cls) is None, cls
