"""Property tests of the e-puck codecs: every command and reply survives the
trip PC -> bytes -> robot (and back), however the stream is split or merged,
and with banners / ``z`` lines / garbage interleaved in text mode."""
from __future__ import annotations

import dataclasses

import pytest
from hypothesis import given, settings, strategies as st, HealthCheck

from hil import epuck_codec as C
from sim_fallback.virtual_epuck import VirtualEpuck

settings.register_profile("epuck", max_examples=60, deadline=None, derandomize=True,
                          suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("epuck")

i16 = st.integers(C.INT16_MIN, C.INT16_MAX)
u16 = st.integers(0, 0xFFFF)
u8 = st.integers(0, 255)


def split(data: bytes, cuts: list[int]) -> list[bytes]:
    """Cut ``data`` at the given positions (hypothesis chooses them)."""
    pos = sorted({c % (len(data) + 1) for c in cuts}) if data else []
    out, last = [], 0
    for p in pos + [len(data)]:
        out.append(data[last:p])
        last = p
    return out


def feed_all(decoder, chunks) -> list:
    out = []
    for c in chunks:
        out += decoder.feed(c)
    return out


cuts = st.lists(st.integers(0, 10_000), max_size=12)

# ----------------------------------------------------------------- commands
text_commands = st.one_of(
    st.builds(C.SetSpeed, st.integers(-5000, 5000), st.integers(-5000, 5000)),
    st.builds(C.SetSteps, i16, i16),
    st.builds(C.SetLed, st.integers(0, 12), st.integers(0, 2)),
    st.builds(C.SetBodyLed, st.integers(0, 2)),
    st.builds(C.SetFrontLed, st.integers(0, 2)),
    st.sampled_from([C.GetSpeed(), C.GetSteps(), C.Stop(), C.GetProximity(), C.GetAmbient(),
                     C.GetBattery(), C.GetVersion(), C.ResetRobot()]),
)

actuators = st.builds(C.Actuators, left=i16, right=i16, settings=u8, leds=u8,
                      rgb=st.tuples(*[st.integers(0, 100)] * 12), sound=u8)

binary_commands = st.one_of(
    st.builds(C.SetSpeed, i16, i16),
    st.builds(C.SetSteps, i16, i16),
    st.builds(C.SetLed, st.integers(0, 9), st.integers(0, 2)),
    st.builds(C.SetActuators, actuators),
    st.builds(C.SetRgb, st.tuples(*[st.integers(0, 100)] * 12)),
    st.sampled_from([C.GetSpeed(), C.GetSteps(), C.GetProximity(), C.GetBattery(),
                     C.GetSensors()]),
)
chains = st.lists(binary_commands, min_size=1, max_size=5)


@given(st.lists(text_commands, max_size=12), cuts)
def test_text_commands_round_trip(cmds, cut):
    data = b"".join(C.encode_text_command(c) for c in cmds)
    assert feed_all(C.TextCommandParser(), split(data, cut)) == cmds


@given(st.lists(chains, max_size=6), cuts)
def test_binary_chains_round_trip(chain_list, cut):
    data = b"".join(C.encode_binary_chain(ch) for ch in chain_list)
    assert feed_all(C.BinaryCommandParser(epuck2=True), split(data, cut)) == chain_list


@given(st.lists(st.one_of(text_commands, chains), max_size=10), cuts)
def test_mixed_text_and_binary_stream(items, cut):
    """The firmware's top level: text lines and binary chains interleaved."""
    data = b"".join(C.encode_binary_chain(i) if isinstance(i, list) else
                    C.encode_text_command(i) for i in items)
    assert feed_all(C.SercomParser(epuck2=True), split(data, cut)) == items


@given(chains, st.binary(max_size=8).map(lambda b: bytes(x for x in b if 0 < x < 0x80)))
def test_ascii_inside_a_chain_is_ignored(chain, ascii_junk):
    enc = C.encode_binary_chain(chain)
    # put ASCII (non-zero, < 0x80) between the first command and the rest
    first = len(C.encode_binary_chain(chain[:1])) - 1
    data = enc[:first] + ascii_junk + enc[first:]
    assert C.BinaryCommandParser().feed(data) == [chain]


@given(actuators)
def test_actuators_round_trip(a):
    assert len(a.encode()) == 19
    assert C.Actuators.decode(a.encode()) == a


f32 = st.floats(width=32, allow_nan=False)
sensor_packets = st.builds(
    C.SensorPacket,
    acc_raw=st.tuples(i16, i16, i16), acc_values=st.tuples(f32, f32, f32),
    gyro_raw=st.tuples(i16, i16, i16), magnetometer=st.tuples(f32, f32, f32),
    temperature=st.integers(-128, 127), proximity=st.tuples(*[u16] * 8),
    ambient=st.tuples(*[u16] * 8), tof_mm=u16, microphones=st.tuples(u16, u16, u16, u16),
    steps=st.tuples(i16, i16), battery_raw=u16, sd_state=u8, ir_remote=st.tuples(u8, u8, u8),
    selector=st.integers(0, 15), ground_proximity=st.tuples(u16, u16, u16),
    ground_ambient=st.tuples(u16, u16, u16), reserved=u8)


# cheap packets for list strategies: random bytes, float fields made finite
fast_packets = st.binary(min_size=103, max_size=103).map(
    lambda b: dataclasses.replace(C.SensorPacket.decode(b), acc_values=(0.5, 0.0, -1.0),
                                  magnetometer=(0.0, 2.0, 0.25)))


@given(sensor_packets)
def test_sensor_packet_round_trip(p):
    assert len(p.encode()) == 103
    assert C.SensorPacket.decode(p.encode()) == p


@given(st.lists(st.builds(C.WifiRequest, u8, actuators), max_size=5), cuts,
       st.binary(max_size=6).filter(lambda b: 0x80 not in b))
def test_wifi_requests_round_trip(reqs, cut, junk):
    data = junk + b"".join(C.encode_wifi_request(r) for r in reqs)
    assert all(len(C.encode_wifi_request(r)) == 21 for r in reqs)
    assert feed_all(C.WifiRequestParser(), split(data, cut)) == reqs


# ------------------------------------------------------------------ replies
text_replies = st.one_of(
    st.sampled_from([C.Ack(x) for x in "dpslbfr"]),
    st.builds(C.Speeds, st.integers(-1100, 1100), st.integers(-1100, 1100)),
    st.builds(C.Steps, i16, i16),
    st.builds(C.Proximity, st.lists(u16, min_size=8, max_size=10).map(tuple)),
    st.builds(C.Ambient, st.lists(u16, min_size=8, max_size=10).map(tuple)),
    st.builds(C.Battery, u16, st.none() | st.integers(0, 100)),
    st.builds(C.Version, st.text(st.characters(min_codepoint=32, max_codepoint=126),
                                 max_size=30)),
)
# garbage that is not itself a reply: no line ends, no letters
garbage = st.binary(min_size=1, max_size=10).map(
    lambda b: bytes(x for x in b if x not in b"\r\n" and not chr(x).isalpha()) or b"#")
noise = st.one_of(st.just(C.BANNER), st.just(C.NOT_FOUND_LINE),
                  st.just(b"HW version: A\r\n"), garbage.map(lambda g: g + b"\r\n"), garbage)


@given(st.lists(st.tuples(text_replies, st.lists(noise, max_size=2)), max_size=10), cuts)
def test_text_replies_with_noise_split_and_merged(items, cut):
    data = b""
    for rep, noises in items:
        data += b"".join(noises) + C.encode_text_reply(rep)
    got = [r for r in feed_all(C.TextReplyDecoder(), split(data, cut)) if not C.is_noise(r)]
    assert got == [rep for rep, _ in items]


def test_text_banner_and_not_found_are_reported():
    d = C.TextReplyDecoder()
    out = d.feed(C.BANNER + C.NOT_FOUND_LINE + b"\x93\x17d\r\n")
    assert out == [C.Banner(), C.CommandNotFound(), C.Stray(b"\x93\x17"), C.Ack("d")]


def test_overlong_line_is_dropped_as_stray():
    d = C.TextReplyDecoder()
    out = d.feed(b"x" * (C.TEXT_LINE_MAX + 1))
    assert isinstance(out[0], C.Stray)
    assert d.feed(b"d\r\n") == [C.Ack("d")]


binary_replies_for = {
    C.GetSpeed: st.builds(C.Speeds, i16, i16),
    C.GetSteps: st.builds(C.Steps, i16, i16),
    C.GetProximity: st.builds(C.Proximity, st.tuples(*[u16] * 8)),
    C.GetBattery: st.builds(C.Battery, u16),
    C.GetSensors: fast_packets,
}


@st.composite
def chain_with_replies(draw):
    chain = draw(chains)
    replies = [draw(binary_replies_for[type(c)]) for c in chain if type(c) in binary_replies_for]
    return chain, replies


@given(st.lists(chain_with_replies(), max_size=6), cuts)
def test_binary_replies_split_and_merged(items, cut):
    dec = C.BinaryReplyDecoder()
    data = b""
    expected = []
    for chain, replies in items:
        dec.expect(chain)
        enc = C.encode_binary_replies(replies)
        assert len(enc) == C.reply_size(chain)
        data += enc
        expected += replies
    assert feed_all(dec, split(data, cut)) == expected
    assert dec.pending == 0 and dec.unexpected_bytes == 0


def test_unexpected_binary_bytes_are_counted_and_dropped():
    dec = C.BinaryReplyDecoder()
    assert dec.feed(C.BANNER) == []
    assert dec.unexpected_bytes == len(C.BANNER)
    dec.expect([C.GetSpeed()])
    assert dec.feed(b"\x10\x00\xf0\xff") == [C.Speeds(16, -16)]


wifi_replies = st.one_of(st.just(C.Empty()), fast_packets)


@given(st.lists(wifi_replies, max_size=6), cuts)
def test_wifi_replies_split_and_merged(reps, cut):
    data = b"".join(C.encode_wifi_reply(r) for r in reps)
    got = feed_all(C.WifiReplyDecoder(), split(data, cut))
    assert [g.__class__ for g in got] == [r.__class__ for r in reps]
    for g, r in zip(got, reps):
        if isinstance(r, C.SensorPacket):
            assert g == C.SensorPacket(**{**r.__dict__, "extra": b"\x00"})


def test_wifi_image_and_unknown_tags():
    img = C.Image(bytes(range(256)) * 150)
    data = b"\x77" + C.encode_wifi_reply(img) + C.encode_wifi_reply(C.Empty())
    dec = C.WifiReplyDecoder()
    got = feed_all(dec, [data[i:i + 1000] for i in range(0, len(data), 1000)])
    assert got == [img, C.Empty()] and dec.skipped_bytes == 1


# --------------------------------------------- replies the virtual robot makes
class StillWheels:
    def __init__(self):
        self.steps = (0.0, 0.0)

    def set_wheel_speeds(self, l, r):
        pass

    def wheel_steps(self):
        return self.steps


@given(st.lists(text_commands.filter(lambda c: not isinstance(c, C.ResetRobot)), max_size=10),
       st.lists(noise, max_size=4), cuts, st.integers(-40000, 40000))
def test_pc_decodes_whatever_the_robot_answers_in_text(cmds, noises, cut, steps):
    wheels = StillWheels()
    wheels.steps = (float(steps), float(-steps))
    robot = VirtualEpuck(wheels, protocol="epuck1")
    answers = [robot.receive(C.encode_text_command(c)) for c in cmds]
    # (V answers two lines as the firmware does: "v,..." and "HW version: ..." -- noise to the PC)
    reference = [[x for x in C.TextReplyDecoder().feed(a) if not C.is_noise(x)] for a in answers]
    assert all(len(r) == 1 for r in reference)
    data = b""
    for k, a in enumerate(answers):
        data += (noises[k] if k < len(noises) else b"") + a
    got = [r for r in feed_all(C.TextReplyDecoder(), split(data, cut)) if not C.is_noise(r)]
    assert got == [r[0] for r in reference]


@given(st.lists(chains, max_size=6), cuts)
def test_pc_decodes_whatever_the_robot_answers_in_binary(chain_list, cut):
    robot = VirtualEpuck(StillWheels(), protocol="epuck2")
    dec = C.BinaryReplyDecoder()
    data = b""
    n_reading = 0
    for ch in chain_list:
        out = robot.receive(C.encode_binary_chain(ch))
        assert len(out) == C.reply_size(ch)
        dec.expect(ch)
        data += out
        n_reading += sum(type(c) in C.BINARY_REPLY_SIZES for c in ch)
    got = feed_all(dec, split(data, cut))
    assert len(got) == n_reading and dec.pending == 0


# ------------------------------------------------------------------- errors
def test_bad_input_gives_clear_errors():
    with pytest.raises(ValueError, match="int16"):
        C.encode_binary_chain([C.SetSpeed(40000, 0)])
    with pytest.raises(ValueError, match="no binary form"):
        C.encode_binary_chain([C.Stop()])
    with pytest.raises(ValueError, match="no SerCom text form"):
        C.encode_text_command(C.GetSensors())
    with pytest.raises(ValueError, match="at least one"):
        C.encode_binary_chain([])
    with pytest.raises(TypeError, match="integer"):
        C.encode_binary_chain([C.SetSpeed(1.5, 0)])
