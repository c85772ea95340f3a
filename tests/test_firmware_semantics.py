"""The virtual e-puck behaves as the firmware does where a PC client notices
(../shared/reference/epuck_protocol.md, "How the real firmware behaves"),
item by item, and its radio model is seeded and per robot."""
from __future__ import annotations

import os
import select
import socket
import struct
import time

import pytest
import serial

from hil import epuck_codec as C
from sim_fallback.radio import IDEAL, REALISTIC_BT, RadioModel, radio_for
from sim_fallback.sercom_firmware import quantise_epuck1
from sim_fallback.virtual_epuck import IdealWheels, VirtualEpuck, serve_pty, serve_tcp


class Wheels:
    def __init__(self):
        self.speeds = (0.0, 0.0)
        self.steps = (0.0, 0.0)

    def set_wheel_speeds(self, left, right):
        self.speeds = (left, right)

    def wheel_steps(self):
        return self.steps


def robot(protocol="epuck1", **kw):
    w = Wheels()
    return VirtualEpuck(w, protocol=protocol, **kw), w


# ---------------------------------------------------------------- text mode
def test_version_answers_two_lines():
    r, _ = robot()
    out = r.receive(b"V\r")
    lines = out.split(b"\r\n")
    assert lines[0].startswith(b"v,Version") and lines[1].startswith(b"HW version:") and lines[2] == b""


def test_text_parsing_is_as_lenient_as_sscanf():
    """sscanf into static variables (Asercom.c:58, 662): a value that is
    missing or does not parse keeps the previous one."""
    r, w = robot()
    assert r.receive(b"D,100,200\r") == b"d\r\n" and r.speeds == (100, 200)
    assert r.receive(b"D\r") == b"d\r\n" and r.speeds == (100, 200)        # missing values: kept
    assert r.receive(b"D,300\r") == b"d\r\n" and r.speeds == (300, 200)
    assert r.receive(b"D,1,2,3\r") == b"d\r\n" and r.speeds == (1, 2)      # extra values ignored
    assert r.receive(b"D, 50,+60\r") == b"d\r\n" and r.speeds == (50, 60)  # %d skips blanks, takes a sign
    assert r.receive(b"D,12abc,7\r") == b"d\r\n" and r.speeds == (12, 60)  # stops at the mismatch
    assert r.receive(b"Dxyz\r") == b"d\r\n" and r.speeds == (12, 60)       # only the letter selects
    assert r.receive(b"P,5,6\r") == b"p\r\n" and r.receive(b"P,9\r") == b"p\r\n"
    assert r.step_counters() == (9, 6)                                      # P: the same (Asercom.c:926)
    assert r.receive(b"B,1\r") == b"b\r\n" and r.receive(b"F\r") == b"f\r\n"
    assert r.front_led                                                      # B and F share LED_action
    assert r.receive(b"S,junk\r") == b"s\r\n"
    assert r.receive(b"D,70000,-5\r") == b"d\r\n"                           # 16-bit int: wraps
    assert r.raw_speeds == (70000 - 65536, -5)
    assert r.receive(b"X\r") == C.NOT_FOUND_LINE


def test_e_echoes_the_raw_d_values_unclamped():
    r, w = robot()
    r.receive(b"D,5000,-3000\r")
    assert r.speeds == (1000, -1000) and w.speeds == (1000.0, -1000.0)
    assert r.receive(b"E\r") == b"e,5000,-3000\r\n"
    assert r.receive(bytes([C.OP_GET_SPEED, 0])) == struct.pack("<hh", 5000, -3000)


def test_e_after_s_prints_the_old_speeds():
    r, w = robot()
    r.receive(b"D,300,-300\r")
    assert r.receive(b"S\r") == b"s\r\n" and r.speeds == (0, 0) and w.speeds == (0.0, 0.0)
    assert r.receive(b"E\r") == b"e,300,-300\r\n"                          # Asercom.c:951-954, 671


def test_led_above_7_writes_every_one_bit_latch():
    r, _ = robot()
    assert r.receive(b"L,8,2\r") == b"l\r\n" and not any(r.ring_leds)      # 2 & 1 = 0 (e_led.c)
    assert r.receive(b"L,9,1\r") == b"l\r\n" and all(r.ring_leds)
    assert r.receive(b"L,8,2\r") == b"l\r\n" and not any(r.ring_leds)      # not a toggle
    assert r.receive(b"L,9,1\r") == b"l\r\n" and all(r.ring_leds)
    e2, _ = robot("epuck2")                   # the epuck1x wrapper sets each LED in turn: 2 toggles
    e2.receive(b"L,2,1\r")
    assert e2.receive(b"L,8,2\r") == b"l\r\n"
    assert e2.ring_leds == [True, True, False, True, True, True, True, True]
    assert r.receive(b"L,3,0\r") == b"l\r\n" and r.ring_leds[3] is False
    r.receive(b"S\r")
    assert not any(r.ring_leds)


def test_leading_crlf_then_any_byte_starts_a_text_line():
    r, _ = robot()
    # after CR/LF the firmware reads the next byte as a text line's first byte,
    # even one with the high bit set
    assert r.receive(b"\r\n" + bytes([C.OP_SET_SPEED]) + b"\r") == C.NOT_FOUND_LINE
    assert r.speeds == (0, 0)


# -------------------------------------------------------------- binary mode
def test_binary_commands_act_as_their_bytes_arrive():
    r, w = robot()
    chain = C.encode_binary_chain([C.SetSpeed(300, -200), C.GetSpeed()])
    assert r.receive(chain[:5]) == b""          # -D and its 4 bytes: no 0x00 yet
    assert r.speeds == (300, -200) and w.speeds == (quantise_epuck1(300), quantise_epuck1(-200))
    assert r.receive(chain[5:]) == struct.pack("<hh", 300, -200)


def test_a_lost_chain_end_swallows_later_text():
    r, _ = robot()
    chain = C.encode_binary_chain([C.SetSpeed(400, 400)])
    assert r.receive(chain[:-1]) == b""          # the closing 0x00 is lost
    assert r.speeds == (400, 400)                # ... the robot already drives
    assert r.receive(b"S\r") == b""              # text inside the open chain: ignored bytes
    assert r.speeds == (400, 400)
    assert r.receive(b"\x00") == b""             # the chain closes; no reading command: no answer
    assert r.receive(b"S\r") == b"s\r\n" and r.speeds == (0, 0)


@pytest.mark.parametrize("letter,size", [("O", 16), ("a", 6), ("A", 12), ("u", 6), ("g", 6), ("t", 1),
                                         ("M", 10), ("I", 3 + 40 * 40 * 2), ("U", 601), ("N", 16), ("b", 2),
                                         ("Q", 4), ("E", 4)])
def test_binary_reading_commands_are_answered_with_the_firmware_sizes(letter, size):
    r, _ = robot()
    out = r.receive(bytes([(0x100 - ord(letter)) & 0xFF, 0]))
    assert len(out) == size
    if letter == "I":
        assert out[:3] == bytes([1, 40, 40])     # mode RGB565, width, height
    if letter == "O":
        r.ambient = list(range(8))
        assert struct.unpack("<8H", r.receive(bytes([0xB1, 0]))) == tuple(range(8))


def test_binary_w_takes_three_argument_bytes():
    r, _ = robot()
    # -W mod reg val, then -E: the three bytes are W's, not opcodes (0xBB would be -E)
    chain = bytes([(0x100 - ord("W")) & 0xFF, 0xBB, 0xBB, 0xBB, C.OP_GET_SPEED, 0])
    assert r.receive(chain) == struct.pack("<hh", 0, 0)


def test_epuck1_speed_is_quantised_like_its_stepper_timer():
    r, w = robot("epuck1")
    r.receive(C.encode_binary_chain([C.SetSpeed(800, -333)]))
    assert w.speeds == pytest.approx((10000 / 12, -10000 / 30))          # 800 runs at 833
    assert r.speeds == (800, -333)
    assert quantise_epuck1(800) == pytest.approx(833.333, abs=1e-3) and quantise_epuck1(0) == 0
    r2, w2 = robot("epuck2")
    r2.receive(C.encode_binary_chain([C.SetSpeed(800, -333)]))
    assert w2.speeds == (800.0, -333.0)


def test_f7_settings_bit2_keeps_the_speeds_and_the_counters():
    """Asercom2.c case 0x9 calls e_set_steps_* for bit 2; the epuck1x wrapper's
    e_set_steps_left/right are empty (e_motors.c), so the counters stay; E
    echoes the values, as they went into speedl/speedr."""
    r, w = robot("epuck2")
    r.receive(C.encode_binary_chain([C.SetActuators(C.Actuators(left=300, right=-300))]))
    w.steps = (1000.0, 2000.0)
    out = r.receive(C.encode_binary_chain([C.SetActuators(C.Actuators(left=7, right=-9, settings=0x04)),
                                           C.GetSpeed()]))
    assert out == struct.pack("<hh", 7, -9)
    assert r.speeds == (300, -300)
    assert r.step_counters() == (1000, 2000)
    pkt = C.SensorPacket.decode(r.receive(C.encode_binary_chain([C.GetSensors()])))
    assert pkt.steps == (1000, 2000)


def test_epuck2_binary_sizes_and_argument_bytes():
    r, _ = robot("epuck2")
    assert len(r.receive(bytes([0x100 - ord("M"), 0]))) == 8                # 3 ground + 1 cliff
    assert r.receive(bytes([0x100 - ord("U"), 0])) == b""                    # commented out
    # 0xF1/0xF0/0xEF take one argument byte: a 0 there does not end the chain
    assert len(r.receive(bytes([0xF1, 0, 0xF0, 0, 0xEF, 0, 0xF5, 0xF4, 0xF3, 0xF2, 0]))) == 3 + 1 + 8 + 2 + 1
    assert len(r.receive(bytes([0x100 - ord("Y"), 0x52, 0, 0]))) == 1


# ------------------------------------------------------------------ banner
def test_no_boot_banner_for_a_pc_that_opens_the_pty_later(no_leaks):
    r, _ = robot("epuck1")
    with serve_pty(r) as srv:
        time.sleep(0.05)
        port = serial.serial_for_url(srv.path, timeout=0.2)
        try:
            assert port.read(200) == b""                  # booted long ago: nothing waiting
            r.power_cycle()                               # reboot while connected: banner now
            data = b""
            deadline = time.monotonic() + 1.0
            while C.BANNER not in data and time.monotonic() < deadline:
                data += port.read(200)
            assert C.BANNER in data
        finally:
            port.close()


def test_no_banner_on_a_late_loopback_cable():
    r, _ = robot("epuck1")
    port = r.open_loopback()
    assert port.read(0.01) == b""
    port.close()


# -------------------------------------------------------------------- WiFi
def _recv_all(s, seconds):
    chunks = []
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        r, _, _ = select.select([s], [], [], max(0.0, deadline - time.monotonic()))
        if r:
            d = s.recv(65536)
            if not d:
                break
            chunks.append(d)
    return chunks


def test_raw_tcp_client_sending_one_request_gets_a_stream(no_leaks):
    radio = RadioModel(wifi_period_s=0.02, wifi_tag_gap_s=0.003)
    r = VirtualEpuck(IdealWheels(), protocol="epuck2-wifi", radio=radio)
    with serve_tcp(r) as srv, socket.create_connection(("127.0.0.1", srv.port), timeout=1) as s:
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        assert _recv_all(s, 0.1) == []                    # nothing before the first request
        s.sendall(C.encode_wifi_request(C.WifiRequest(C.WIFI_REQ_SENSORS, C.Actuators(left=100))))
        chunks = _recv_all(s, 1.0)                        # ... and nothing sent after it
    data = b"".join(chunks)
    packets = C.WifiReplyDecoder().feed(data)
    assert len(packets) >= 20, len(packets)               # ~50 per second
    assert all(isinstance(p, C.SensorPacket) and p.selector == 15 for p in packets)
    assert r.speeds == (100, 0)
    # tag and body are two send() calls on the robot, so a reader sees the tag alone
    sizes = list(srv.write_sizes)
    assert sizes[:4] == [1, C.WIFI_SENSORS_SIZE, 1, C.WIFI_SENSORS_SIZE]
    assert b"\x02" in chunks


def test_wifi_robots_each_listen_on_their_own_loopback_address_port_1000(no_leaks):
    robots = [VirtualEpuck(IdealWheels(), protocol="epuck2-wifi", name=f"w{k}") for k in range(3)]
    try:
        servers = [serve_tcp(rb, 1000, host=f"127.0.0.{20 + k}") for k, rb in enumerate(robots)]
    except PermissionError:
        pytest.skip("binding port 1000 needs privileges here")
    except OSError as e:
        pytest.skip(f"port 1000 on 127.0.0.2x is taken here: {e}")
    try:
        assert [s.url for s in servers] == [f"socket://127.0.0.{20 + k}:1000" for k in range(3)]
        for k, srv in enumerate(servers):
            with socket.create_connection((f"127.0.0.{20 + k}", 1000), timeout=1) as s:
                s.sendall(C.encode_wifi_request(C.WifiRequest(C.WIFI_REQ_SENSORS, C.Actuators(left=10 * k))))
                d = b""
                while len(d) < 1 + C.WIFI_SENSORS_SIZE:
                    d += s.recv(4096)
            assert robots[k].speeds == (10 * k, 0)
    finally:
        for s in servers:
            s.close()
    with pytest.raises(ValueError, match="loopback"):
        serve_tcp(robots[0], 0, host="10.0.0.1")


# ------------------------------------------------------------------- radio
def test_radio_latency_is_seeded_per_robot_and_realistic():
    a = REALISTIC_BT.with_seed(3).channel("e1:down")
    b = REALISTIC_BT.with_seed(3).channel("e1:down")
    c = REALISTIC_BT.with_seed(3).channel("e2:down")
    da = [a.latency(k * 0.05) for k in range(3000)]       # a transfer every 50 ms
    assert da == [b.latency(k * 0.05) for k in range(3000)]
    assert da != [c.latency(k * 0.05) for k in range(3000)]
    s = sorted(da)
    med, p99 = s[1500], s[2970]
    print(f"realistic Bluetooth one-way latency: median {med * 1e3:.1f} ms, p99 {p99 * 1e3:.1f} ms, "
          f"stalls {a.stalls}/3000")
    assert 0.012 <= med <= 0.020 and 0.03 <= p99 <= 0.35 and a.stalls > 0
    assert max(da) < 0.5                                  # stalls stay below the loss threshold
    assert radio_for("ideal", "epuck1-text") == IDEAL and IDEAL.ideal


def test_realistic_radio_delivers_bytes_in_fragments_over_a_pty(no_leaks):
    r = VirtualEpuck(IdealWheels(), protocol="epuck2", radio=radio_for("realistic", "epuck2", 1))
    with serve_pty(r) as srv:
        fd = os.open(srv.path, os.O_RDWR | os.O_NOCTTY)
        try:
            import tty
            tty.setraw(fd)
            t0 = time.monotonic()
            os.write(fd, C.encode_binary_chain([C.GetSensors()]))
            reads, got = [], b""
            while len(got) < C.SensorPacket.SIZE and time.monotonic() - t0 < 2:
                rr, _, _ = select.select([fd], [], [], 0.5)
                if rr:
                    d = os.read(fd, 4096)
                    reads.append(len(d))
                    got += d
            rtt = time.monotonic() - t0
        finally:
            os.close(fd)
    assert len(got) == C.SensorPacket.SIZE
    assert len(reads) > 2, reads                          # not one piece: fragments
    assert 0.005 <= rtt <= 1.0


def test_a_request_and_its_answer_meet_at_most_one_stall():
    """A stall is the link's: both directions share it, and the next one comes
    no sooner than one longest stall later -- two independent stalls (one on
    the request, one on the answer) used to add up past the 0.5 s loss
    threshold (0.2 + 0.2 s here)."""
    m = RadioModel(name="stally", stall_probability=1.0, stall_s=(0.2, 0.2))
    up, down = m.link("e1")
    rtts = []
    now = 0.0
    for _ in range(200):
        (t_robot, _), = up.schedule(now, b"-D")
        (t_pc, _), = down.schedule(t_robot, b"d")
        rtts.append(t_pc - now)
        now = t_pc + 0.01
    assert max(rtts) == pytest.approx(0.2)                # one stall, never two
    assert up.stalls == down.stalls > 0                   # one clock for the link
    # realistic Bluetooth: 100k exchanges at 10 Hz, every round trip below the threshold
    up, down = REALISTIC_BT.with_seed(5).link("e2")
    worst, now = 0.0, 0.0
    for _ in range(100_000):
        t_robot = up.schedule(now, b"x" * 12)[-1][0]
        t_pc = down.schedule(t_robot, b"y" * 103)[-1][0]
        worst = max(worst, t_pc - now)
        now += 0.1
    print(f"realistic Bluetooth: worst round trip of 100k exchanges {worst * 1000:.0f} ms, "
          f"{up.stalls} stalls")
    assert worst < 0.5 and up.stalls > 100
