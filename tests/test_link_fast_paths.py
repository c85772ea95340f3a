"""The link path's fast paths (issue 25) give exactly what the plain paths give.

* the virtual firmware fed a whole buffer at once answers and acts as when fed
  the same bytes one at a time (its own reference behaviour);
* the choke point's fast paths for int / float return what the full check
  returns, and refuse what it refuses;
* the binary dialect's cached drive exchanges carry the bytes the codec encodes;
* the binary reply decoder's one-reply shortcut decodes as the general path.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil import epuck_codec as C
from hil.epuck_codec import checks
from hil.link_dialects import BinaryDialect, Verdict
from sim_fallback.virtual_epuck import VirtualEpuck

from firmware_doubles import LoggedWheels


def _robot(protocol: str):
    w = LoggedWheels()
    return VirtualEpuck(w, protocol=protocol, clock=lambda: 0.0, banner_at_boot=False), w


_OPS = [C.OP_SET_SPEED, C.OP_GET_SPEED, C.OP_GET_STEPS, C.OP_SET_STEPS, C.OP_SET_LED,
        C.OP_GET_BATTERY, C.OP_GET_PROXIMITY, 0x00]
_pieces = st.one_of(
    st.sampled_from(_OPS).map(lambda b: bytes([b])),
    st.binary(min_size=1, max_size=5),
    st.builds(lambda l, r: C.encode_binary_chain([C.SetSpeed(l, r), C.GetSpeed()]),
              st.integers(-2000, 2000), st.integers(-2000, 2000)),
    st.sampled_from([b"D,100,-100\r", b"E\r", b"\r\n", b"S\n", b"B,1\r"]),
)


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(["epuck1", "epuck2"]), st.lists(_pieces, min_size=1, max_size=12),
       st.integers(1, 9))
def test_firmware_fed_in_chunks_acts_as_fed_byte_by_byte(protocol, pieces, chunk):
    stream = b"".join(pieces)
    whole, w_whole = _robot(protocol)
    single, w_single = _robot(protocol)
    out_whole = b"".join(whole.receive(stream[k:k + chunk]) for k in range(0, len(stream), chunk))
    out_single = b"".join(single.receive(stream[k:k + 1]) for k in range(len(stream)))
    assert out_whole == out_single
    assert w_whole.log == w_single.log
    assert list(whole.history) == list(single.history)
    assert whole.speeds == single.speeds
    fw_w, fw_s = whole._firmware, single._firmware
    assert (fw_w.speed, fw_w.position, fw_w.led, fw_w._mode) == (fw_s.speed, fw_s.position, fw_s.led, fw_s._mode)


_values = st.one_of(st.integers(-1500, 1500), st.floats(allow_nan=True, allow_infinity=True),
                    st.floats(-1200, 1200), st.booleans(),
                    st.floats(-1200, 1200).map(np.float64), st.integers(-1500, 1500).map(np.int64))


def _outcome(fn, *a):
    try:
        v = fn(*a)
        return ("ok", v, type(v))
    except (TypeError, ValueError) as e:
        return (type(e), None, None)


@settings(max_examples=500, deadline=None)
@given(_values, st.sampled_from([1000, 1200]))
def test_choke_point_fast_paths_match_the_full_check(v, limit):
    fast = _outcome(checks._wheel_value, "left", v, limit)
    full = _outcome(checks._wheel_value_checked, "left", v, limit)
    assert fast == full
    if fast[0] == "ok":
        assert type(fast[1]) is int and -limit <= fast[1] <= limit


@pytest.mark.parametrize("v", [math.nan, math.inf, -math.inf, 1000.5, -1000.5, 1001, True, np.float64("nan")])
def test_choke_point_still_refuses(v):
    with pytest.raises((TypeError, ValueError)):
        C.check_wheel_steps(v, 0, 1000)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(st.integers(-1000, 1000), st.integers(-1000, 1000)), min_size=1, max_size=30))
def test_cached_drive_exchanges_carry_the_codec_bytes(commands):
    d = BinaryDialect()
    for left, right in commands:
        ex = d.drive(left, right)
        assert ex.request == C.encode_binary_chain([C.SetSpeed(left, right), C.GetSpeed()])
        assert [type(c) for c in ex.chain] == [C.SetSpeed, C.GetSpeed]
        assert ex.accept(C.Speeds(left, right)) is Verdict.ACK
        assert ex.accept(C.Speeds(left + 1, right)) is Verdict.RETRY


@settings(max_examples=300, deadline=None)
@given(st.binary(min_size=0, max_size=12), st.integers(1, 3))
def test_binary_decoder_shortcut_matches_the_general_path(data, n_expected):
    cmds = [C.GetSpeed()] * n_expected
    a, b = C.BinaryReplyDecoder(), C.BinaryReplyDecoder()
    a.expect(cmds)
    b.expect(cmds)
    got_a = a.feed(data)                              # may take the one-reply shortcut
    got_b = [r for k in range(len(data)) for r in b.feed(data[k:k + 1])]   # never does
    assert got_a == got_b and a.pending == b.pending and a.unexpected_bytes == b.unexpected_bytes


@settings(max_examples=400, deadline=None)
@given(st.integers(-40000, 40000), st.integers(-40000, 40000))
def test_one_pack_drive_chain_is_the_codec_chain(left, right):
    """``encode_drive_chain`` (the dialect's drive bytes) against the general
    chain encoder: the same bytes for every int16 pair, the same refusal
    outside int16."""
    try:
        want = C.encode_binary_chain([C.SetSpeed(left, right), C.GetSpeed()])
    except ValueError:
        with pytest.raises(ValueError):
            C.encode_drive_chain(left, right)
        return
    assert C.encode_drive_chain(left, right) == want
