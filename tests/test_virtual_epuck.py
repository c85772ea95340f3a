"""The virtual e-puck behaves as the firmware does, over every way it is served."""
from __future__ import annotations

import os
import socket
import time

import pytest
import serial

from hil import epuck_codec as C
from hil.model import RobotSpec
from sim_fallback.server_loop import ServerLoop
from sim_fallback.virtual_epuck import IdealWheels, VirtualEpuck, serve_pty, serve_tcp


class FakeWheels:
    """A wheel port whose cumulative steps the test sets by hand."""

    def __init__(self):
        self.speeds = (0.0, 0.0)
        self.steps = (0.0, 0.0)

    def set_wheel_speeds(self, left, right):
        self.speeds = (left, right)

    def wheel_steps(self):
        return self.steps


def robot(protocol="epuck1", **kw):
    w = FakeWheels()
    return VirtualEpuck(w, protocol=protocol, **kw), w


def text(r, line: bytes) -> bytes:
    return r.receive(line)


# ------------------------------------------------------------- text firmware
def test_reply_formats_exact():
    r, w = robot()
    assert text(r, b"D,100,-200\r") == b"d\r\n"
    assert w.speeds == (100.0, -200.0)
    assert text(r, b"E\r") == b"e,100,-200\r\n"
    assert text(r, b"P,5,-5\r") == b"p\r\n"
    assert text(r, b"Q\r") == b"q,5,-5\r\n"
    assert text(r, b"L,3,1\r") == b"l\r\n"
    assert text(r, b"B,1\r") == b"b\r\n"
    assert text(r, b"F,1\r") == b"f\r\n"
    assert text(r, b"N\r") == b"n,0,0,0,0,0,0,0,0\r\n"
    assert text(r, b"O\r") == b"o,0,0,0,0,0,0,0,0\r\n"
    assert text(r, b"b\r") == b"b,3400 (100%)\r\n"        # Asercom.c:633: raw and percentage
    assert text(r, b"V\r").startswith(b"v,Version ")
    assert text(r, b"S\r") == b"s\r\n"
    assert text(r, b"X\r") == b"z,Command not found\r\n"


def test_lowercase_accepted_except_b_and_leading_crlf_skipped():
    r, w = robot()
    assert text(r, b"\r\n\nd,10,20\n") == b"d\r\n"
    assert r.speeds == (10, 20)
    assert text(r, b"e\r") == b"e,10,20\r\n"
    assert text(r, b"b\r").startswith(b"b,")      # battery, not body LED
    assert text(r, b"s\r") == b"s\r\n"


def test_split_lines_are_reassembled():
    r, _ = robot()
    assert r.receive(b"D,3") == b""
    assert r.receive(b"00,4") == b""
    assert r.receive(b"00\rE\r") == b"d\r\ne,300,400\r\n"


@pytest.mark.parametrize("protocol,limit", [("epuck1", 1000), ("epuck2", 1100)])
def test_speed_clamp(protocol, limit):
    r, w = robot(protocol)
    text(r, b"D,5000,-5000\r")
    assert r.speeds == (limit, -limit) and w.speeds == (limit, -limit)
    r.receive(C.encode_binary_chain([C.SetSpeed(-3000, 3000)]))
    assert r.speeds == (-limit, limit)


def test_clamp_follows_robot_spec():
    r, _ = robot(robot_spec=RobotSpec(max_steps_per_s=800))
    text(r, b"D,900,-900\r")
    assert r.speeds == (800, -800)


def test_banner_at_boot_and_after_reset():
    """R (Asercom.c:943-950): ``r`` now; the robot reboots (input is lost
    meanwhile) and prints the banner when it is up, as its own burst."""
    r, w = robot()
    assert r.boot_output() == C.BANNER
    later = []
    r._unsolicited = later.append                # what the robot sends by itself
    text(r, b"D,100,100\r")
    text(r, b"L,9,1\r")
    assert text(r, b"R\r") == b"r\r\n"
    assert r.speeds == (0, 0) and w.speeds == (0.0, 0.0)
    assert not any(r.ring_leds)
    assert text(r, b"V\r") == b""                 # booting: the UART is not read
    deadline = time.monotonic() + 3
    while not later and time.monotonic() < deadline:
        time.sleep(0.01)
    assert later == [C.BANNER]
    assert text(r, b"E\r") == b"e,0,0\r\n"        # static variables reset by the reboot
    e2 = robot("epuck2")[0]
    assert e2.boot_output() == b""
    assert text(e2, b"D,5,5\r") == b"d\r\n" and text(e2, b"R\r") == b""   # commented out (Asercom2.c)
    assert e2.speeds == (5, 5)


def test_step_counters_follow_wheels_and_wrap():
    r, w = robot()
    w.steps = (1234.9, -10.5)
    assert text(r, b"Q\r") == b"q,1234,-10\r\n"
    w.steps = (40000.0, -40000.0)                # wraps as int16
    assert text(r, b"Q\r") == f"q,{40000 - 65536},{-40000 + 65536}\r\n".encode()
    text(r, b"P,0,100\r")                        # offset set by P
    assert text(r, b"Q\r") == b"q,0,100\r\n"
    w.steps = (40010.0, -39990.0)
    assert text(r, b"Q\r") == b"q,10,110\r\n"
    w.steps = (40010.0 + 32767, -39990.0)
    assert text(r, b"Q\r") == b"q,-32759,110\r\n"


def test_leds():
    r, _ = robot()
    text(r, b"L,2,1\r")
    assert r.ring_leds == [False, False, True] + [False] * 5
    text(r, b"L,2,2\r")                          # toggle
    assert not r.ring_leds[2]
    text(r, b"L,8,1\r")                          # n > 7: all eight
    assert all(r.ring_leds)
    text(r, b"B,1\r"), text(r, b"F,1\r")
    assert r.body_led and r.front_led
    text(r, b"F,2\r")
    assert not r.front_led
    text(r, b"S\r")                              # stop: ring LEDs off
    assert not any(r.ring_leds)


def test_battery_settable_low():
    r, _ = robot()
    r.set_low_battery(2600)
    assert text(r, b"b\r") == b"b,2600 (0%)\r\n"
    assert r.receive(C.encode_binary_chain([C.GetBattery()])) == (2600).to_bytes(2, "little")


# ----------------------------------------------------------- binary firmware
def test_binary_chain_without_reading_gets_no_reply():
    r, _ = robot()
    assert r.receive(C.encode_binary_chain([C.SetSpeed(100, -100), C.SetLed(1, 1)])) == b""
    assert r.speeds == (100, -100) and r.ring_leds[1]


def test_binary_replies_after_chain_close():
    r, w = robot()
    w.steps = (7.0, -7.0)
    chain = C.encode_binary_chain([C.SetSpeed(300, -20), C.GetSpeed(), C.GetSteps()])
    assert r.receive(chain[:-1]) == b""           # not before the 0x00
    assert r.receive(chain[-1:]) == bytes.fromhex("2c01ecff0700f9ff")


def test_binary_leds_body_front_and_ascii_ignored():
    r, _ = robot()
    chain = bytes([C.OP_SET_LED, 8, 1]) + b"hello" + bytes([C.OP_SET_LED, 9, 1, 0])
    assert r.receive(chain) == b""
    assert r.body_led and r.front_led
    assert r.commands()[-2:] == [C.SetLed(8, 1), C.SetLed(9, 1)]


def test_epuck1_does_not_know_epuck2_opcodes():
    r, _ = robot("epuck1")
    assert r.receive(C.encode_binary_chain([C.GetSensors(), C.GetSpeed()])) == b"\0\0\0\0"


def test_epuck2_combined_cycle():
    r, w = robot("epuck2")
    w.steps = (100.0, -100.0)
    r.battery_raw = 3100
    act = C.Actuators(left=500, right=-1500, leds=0b110001)
    out = r.receive(C.encode_binary_chain([C.SetActuators(act), C.GetSensors()]))
    assert len(out) == 103
    pkt = C.SensorPacket.decode(out)
    assert pkt.steps == (100, -100) and pkt.battery_raw == 3100 and pkt.selector == 3
    assert r.speeds == (500, -1100)
    assert r.ring_leds[0] and not r.ring_leds[2] and r.body_led and r.front_led


def test_wifi_framing():
    r, w = robot("epuck2-wifi", wifi_stream=False)      # one packet per request (lockstep mode)
    req = C.encode_wifi_request(C.WifiRequest(C.WIFI_REQ_SENSORS, C.Actuators(left=200, right=100)))
    out = r.receive(req[:7]) + r.receive(req[7:])
    assert out[0] == 0x02 and len(out) == 105
    assert r.speeds == (200, 100)
    assert C.WifiReplyDecoder().feed(out)[0].selector == 15
    assert r.receive(C.encode_wifi_request(C.WifiRequest(0))) == b"\x03"
    img = r.receive(C.encode_wifi_request(C.WifiRequest(C.WIFI_REQ_IMAGE)))
    assert img[0] == 0x01 and len(img) == 1 + C.WIFI_IMAGE_SIZE


def test_history_records_time_and_commands():
    clock = iter(range(100)).__next__
    r = VirtualEpuck(FakeWheels(), clock=lambda: float(clock()))
    r.receive(b"D,1,2\rS\r")
    assert [c for _, c in r.history] == [C.SetSpeed(1, 2), C.Stop()]
    assert r.commands(since=1) == [C.Stop()]


def test_ideal_wheels_integrate_speed():
    t = [0.0]
    w = IdealWheels(clock=lambda: t[0])
    r = VirtualEpuck(w)
    text(r, b"D,100,-50\r")
    t[0] = 2.5
    assert text(r, b"Q\r") == b"q,250,-125\r\n"


def test_bad_protocol():
    with pytest.raises(ValueError, match="unknown e-puck protocol"):
        VirtualEpuck(FakeWheels(), protocol="epuck3")


# ------------------------------------------------------------------ loopback
def test_loopback_is_synchronous_and_faults_apply(no_leaks):
    r, _ = robot()
    port = r.open_loopback()
    assert port.discard_input() == 0               # booted long ago: no banner for a late cable
    port.write(b"D,10,10\r")
    assert r.speeds == (10, 10)                     # done when write returns
    assert port.read(0) == b"d\r\n"
    r.drop_link()
    port.write(b"D,20,20\r")
    assert r.speeds == (10, 10) and port.read(0.01) == b""
    r.restore_link()
    r.reply_delay_s = 0.05
    t = time.monotonic()
    port.write(b"E\r")
    data = b""
    while not data.endswith(b"\n"):
        data += port.read(0.2)
    assert data == b"e,10,10\r\n" and time.monotonic() - t >= 0.045
    r.reply_delay_s = 0
    r.inject_garbage(b"\x01\x02")
    r.inject_banner(before_next_reply=True)
    port.write(b"S\r")
    assert port.read(0) == b"\x01\x02" + C.BANNER + b"s\r\n"
    port.close()
    with pytest.raises(OSError):
        port.write(b"S\r")


# ----------------------------------------------------------------------- pty
def read_until(port, end: bytes, timeout=1.0) -> bytes:
    deadline = time.monotonic() + timeout
    data = b""
    while not data.endswith(end) and time.monotonic() < deadline:
        data += port.read(port.in_waiting or 1)
    return data


def test_pty_server_speaks_like_a_serial_port(no_leaks):
    r, w = robot()
    with serve_pty(r) as srv:
        assert os.fspath(srv).startswith("/dev/pts/")
        with serial.serial_for_url(srv.path, baudrate=115200, timeout=0.5) as port:
            port.write(b"D,100,50\r")
            assert read_until(port, b"d\r\n").endswith(b"d\r\n")
            assert r.speeds == (100, 50)
            port.write(C.encode_binary_chain([C.GetSpeed()]))
            assert port.read(4) == bytes.fromhex("64003200")
        # reopen the same path (as a reconnecting link does)
        with serial.serial_for_url(srv.path, timeout=0.5) as port:
            port.write(b"E\r")
            assert read_until(port, b"\n") == b"e,100,50\r\n"


def test_pty_drop_is_silent_and_robot_keeps_driving(no_leaks):
    r, _ = robot()
    with serve_pty(r) as srv, serial.serial_for_url(srv.path, timeout=0.1) as port:
        port.write(b"D,300,300\r")
        assert read_until(port, b"d\r\n").endswith(b"d\r\n")   # maybe after the boot banner
        r.drop_link()
        port.write(b"S\r")
        assert port.read(10) == b""
        assert r.speeds == (300, 300)               # no firmware watchdog
        r.restore_link()
        port.write(b"S\r")
        assert read_until(port, b"\n") == b"s\r\n"


def test_pty_delay_garbage_banner(no_leaks):
    r, _ = robot()
    with serve_pty(r) as srv, serial.serial_for_url(srv.path, timeout=0.5) as port:
        port.write(b"S\r")
        read_until(port, b"s\r\n")
        r.reply_delay_s = 0.1
        t = time.monotonic()
        port.write(b"D,1,1\r")
        assert read_until(port, b"\n") == b"d\r\n"
        assert time.monotonic() - t >= 0.09
        r.reply_delay_s = 0
        r.inject_garbage(b"\xff\xfe")
        r.inject_banner()
        assert read_until(port, C.BANNER) == b"\xff\xfe" + C.BANNER


# ----------------------------------------------------------------------- tcp
def test_tcp_server_drop_and_restore(no_leaks):
    r, _ = robot("epuck2-wifi")
    with serve_tcp(r) as srv:
        assert srv.url == f"socket://127.0.0.1:{srv.port}"
        req = C.encode_wifi_request(C.WifiRequest(C.WIFI_REQ_SENSORS, C.Actuators(left=50)))
        with socket.create_connection(("127.0.0.1", srv.port), timeout=1) as s:
            s.sendall(req)
            data = b""
            while len(data) < 105:
                data += s.recv(4096)
            assert data[0] == 2 and r.speeds == (50, 0)
            r.drop_link()
            assert s.recv(10) == b""                # connection closed
        with socket.create_connection(("127.0.0.1", srv.port), timeout=1) as s:
            assert s.recv(10) == b""                # refused by accept-and-close
        r.restore_link()
        with socket.create_connection(("127.0.0.1", srv.port), timeout=1) as s:
            s.sendall(C.encode_wifi_request(C.WifiRequest(0)))
            assert s.recv(10) == b"\x03"


def test_tcp_no_banner_for_a_client_that_connects_after_boot(no_leaks):
    r, _ = robot("epuck1")
    with serve_tcp(r) as srv, socket.create_connection(("127.0.0.1", srv.port), timeout=1) as s:
        s.sendall(b"V\r")
        data = b""
        while data.count(b"\r\n") < 2:
            data += s.recv(4096)
        assert data.startswith(b"v,Version") and C.BANNER not in data


def test_many_robots_share_one_server_loop(no_leaks):
    with ServerLoop() as loop:
        robots = [robot()[0] for _ in range(5)]
        servers = [serve_pty(rb, loop=loop) for rb in robots]
        ports = [serial.serial_for_url(s.path, timeout=0.5) for s in servers]
        for i, p in enumerate(ports):
            p.write(f"D,{i},{-i}\r".encode())
        for p in ports:
            assert read_until(p, b"d\r\n").endswith(b"d\r\n")
        assert [rb.speeds for rb in robots] == [(i, -i) for i in range(5)]
        for p in ports:
            p.close()
        for s in servers:
            s.close()
        assert not loop.errors
