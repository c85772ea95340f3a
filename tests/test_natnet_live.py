"""NatNet live source against a fake Motive on loopback (127.0.0.1, unicast only).

The fake server lays packets out as Motive does (NatNet 3.1 and 4.1
FRAMEOFDATA / MODELDEF / SERVERINFO, little-endian) and answers on an
ephemeral port; every loop is bounded in count and time.
"""
from __future__ import annotations

import math
import socket
import struct
import threading
import time

import pytest

pytest.importorskip("natnet", reason="NatNet tests need the PyPI package 'natnet' 0.3.x")

from hil.sources.base import BodyMap, PoseTracker  # noqa: E402
from hil.sources.natnet_live import NatNetConnectError, NatNetSource  # noqa: E402

LOOPBACK = "127.0.0.1"


# ------------------------------------------------------------ packet layout
def _section(v, n, body: bytes) -> bytes:
    head = struct.pack("<i", n)
    if v >= (4, 1):
        head += struct.pack("<i", len(body))
    return head + body


def encode_frame(v, frame_no, rbs, timestamp):
    """rbs: list of (id, (x,y,z), (qx,qy,qz,qw), mean_error, valid)."""
    p = struct.pack("<i", frame_no)
    p += _section(v, 1, b"all\0" + struct.pack("<i", 1) + struct.pack("<3f", 0.1, 0.02, -0.3))
    p += _section(v, 0, b"")  # legacy unlabeled markers
    p += _section(v, len(rbs), b"".join(
        struct.pack("<i3f4ffh", i, *pos, *q, err, 1 if ok else 0) for i, pos, q, err, ok in rbs))
    p += _section(v, 0, b"")  # skeletons
    if v >= (4, 1):
        p += _section(v, 0, b"")  # assets
    p += _section(v, 1, struct.pack("<i3ffhf", (1 << 16) | 1, 0.1, 0.02, -0.3, 0.014, 0, 0.0))
    p += _section(v, 0, b"")  # force plates
    p += _section(v, 0, b"")  # devices
    p += struct.pack("<IId", 0, 0, timestamp) + struct.pack("<QQQ", 11, 22, 33)
    if v >= (4, 1):
        p += struct.pack("<II", 0, 0)  # precision timestamp
    p += struct.pack("<hi", 0, 0)     # frame params, end of data
    return struct.pack("<HH", 7, len(p)) + p


def encode_serverinfo(v):
    p = b"Motive".ljust(256, b"\0") + bytes([3, 1, 0, 0]) + bytes([v[0], v[1], 0, 0])
    return struct.pack("<HH", 1, len(p)) + p


def encode_modeldef(v, bodies):
    p = struct.pack("<i", len(bodies))
    for i, name in bodies.items():
        d = name.encode() + b"\0" + struct.pack("<ii3f", i, -1, 0, 0, 0)
        if v >= (4, 2):
            d += struct.pack("<4f", 0, 0, 0, 1)
        if v >= (3, 0):
            d += struct.pack("<i", 0)  # no markers
        p += struct.pack("<i", 1) + (struct.pack("<i", len(d)) if v >= (4, 1) else b"") + d
    return struct.pack("<HH", 5, len(p)) + p


class FakeMotive(threading.Thread):
    """Answers CONNECT and REQUEST_MODELDEF, then streams frames to the client (unicast)."""

    def __init__(self, version, frames, names=None, answer=True, junk_first=False,
                 period_s=0.005, max_s=5.0):
        super().__init__(daemon=True)
        self.version, self.frames, self.names = version, frames, names or {}
        self.answer, self.junk_first, self.period_s, self.max_s = answer, junk_first, period_s, max_s
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((LOOPBACK, 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.received = []
        self.done = threading.Event()

    def run(self):
        client, modeldef_sent, k = None, False, 0
        end = time.monotonic() + self.max_s
        try:
            while time.monotonic() < end and not self.done.is_set():
                try:
                    data, addr = self.sock.recvfrom(4096)
                    assert addr[0] == LOOPBACK
                    msg = struct.unpack_from("<H", data)[0]
                    self.received.append(msg)
                    if msg == 0 and self.answer:
                        client = addr
                        self.sock.sendto(encode_serverinfo(self.version), addr)
                    elif msg == 4 and self.names:
                        self.sock.sendto(encode_modeldef(self.version, self.names), addr)
                        modeldef_sent = True
                except socket.timeout:
                    pass
                if client and (modeldef_sent or not self.names) and k < len(self.frames):
                    if self.junk_first and k == 0:
                        self.sock.sendto(struct.pack("<HH", 7, 6) + b"\x01\x00", client)
                    self.sock.sendto(self.frames[k], client)
                    k += 1
                    time.sleep(self.period_s)
        finally:
            self.sock.close()


def _frames(v, n=20):
    out = []
    for k in range(n):
        yaw = 0.05 * k
        q = (0.0, math.sin(yaw / 2), 0.0, math.cos(yaw / 2))
        out.append(encode_frame(v, 1000 + k, [
            (1, (0.01 * k, 0.05, -0.5), q, 0.0002, True),
            (2, (1.0, 0.05, 1.0), (0.0, 0.0, 0.0, -1.0), 0.0003, k % 5 != 3),
        ], 50.0 + k / 120))
    return out


@pytest.mark.parametrize("version", [(3, 1), (4, 1)])
def test_frames_from_fake_motive(version):
    srv = FakeMotive(version, _frames(version), names={1: "epuck_a", 2: "box"})
    srv.start()
    with NatNetSource(LOOPBACK, LOOPBACK, command_port=srv.port, connect_timeout_s=2.0,
                      idle_timeout_s=1.0) as src:
        assert src.server_name == "Motive"
        assert src.protocol_version.startswith(f"{version[0]}.{version[1]}")
        got = list(src)
    srv.done.set()
    srv.join(2)
    assert 0 in srv.received and 4 in srv.received  # CONNECT, REQUEST_MODELDEF
    assert [f.index for f in got] == list(range(1000, 1020))
    for k, f in enumerate(got):
        assert f.t == pytest.approx(50.0 + k / 120)
        a = f.bodies["epuck_a"]
        assert a.valid
        assert (a.x, a.y) == pytest.approx((0.01 * k, 0.5), abs=1e-6)  # floor y = -Z
        assert a.yaw == pytest.approx(0.05 * k, abs=1e-6)
        b = f.bodies["box"]
        assert b.valid == (k % 5 != 3)
        if b.valid:
            assert (b.x, b.y, b.yaw) == pytest.approx((1.0, -1.0, 0.0), abs=1e-6)
    # the live frames feed the tracker and body map like any other source
    tr = PoseTracker(stale_after_s=0.1, smoothing_s=0.0)
    bm = BodyMap({"epuck_a": "epuck1", "box": "object"})
    tr.feed(bm.apply(f) for f in got)
    assert tr.velocity("epuck1").vx == pytest.approx(1.2, rel=1e-3)  # 0.01 m per 1/120 s


def test_ids_when_no_model_definitions_and_bad_packets_survive():
    v = (4, 1)
    srv = FakeMotive(v, _frames(v, 5), names=None, junk_first=True)
    srv.start()
    with NatNetSource(LOOPBACK, LOOPBACK, command_port=srv.port, connect_timeout_s=2.0,
                      idle_timeout_s=1.0, request_modeldef=False) as src:
        got = list(src)
        assert src.decode_errors >= 1  # the truncated packet was counted, not fatal
        assert src.latest() is got[-1]
    srv.done.set()
    srv.join(2)
    assert len(got) == 5 and set(got[0].bodies) == {"1", "2"}
    assert BodyMap({1: "epuck1"}).apply(got[0]).bodies["epuck1"].valid


def test_connect_timeout_is_a_clear_error():
    srv = FakeMotive((4, 1), [], answer=False, max_s=2.0)
    srv.start()
    t0 = time.monotonic()
    with pytest.raises(NatNetConnectError, match=rf"{LOOPBACK}:{srv.port}"):
        NatNetSource(LOOPBACK, LOOPBACK, command_port=srv.port, connect_timeout_s=0.3)
    assert time.monotonic() - t0 < 2.0
    srv.done.set()
    srv.join(2)
