"""The lab twin's NatNet server against the natnet client's decoder and our
NatNet source, on loopback only (127.0.0.1; multicast with interface
127.0.0.1 and TTL 0).  Every loop is bounded in count and time."""
from __future__ import annotations

import math
import socket
import struct
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

natnet = pytest.importorskip("natnet", reason="NatNet tests need the PyPI package 'natnet' 0.3.x")
from natnet.data_descriptions import DataDescriptions  # noqa: E402
from natnet.data_frame import DataFrame  # noqa: E402
from natnet.packet_buffer import PacketBuffer  # noqa: E402
from natnet.server_info import ServerInfo  # noqa: E402
from natnet.version import Version  # noqa: E402

from hil.lab_config import LabConfigError, parse_lab_config  # noqa: E402
from hil.sources.natnet_live import NatNetSource  # noqa: E402
from sim_fallback.natnet_server import (NAT_KEEPALIVE, VERSIONS, NatNetServer,  # noqa: E402
                                        RigidBodySample, encode_frame, encode_modeldef,
                                        encode_serverinfo, floor_bodies_to_natnet)

LOOPBACK = "127.0.0.1"
f32 = st.floats(-1e4, 1e4, allow_nan=False, width=32)


def _decode(pkt: bytes, version, cls):
    buf = PacketBuffer(pkt)
    msg_id, size = buf.read_uint16(), buf.read_uint16()
    assert size == len(pkt) - 4
    return msg_id, cls.read_from_buffer(buf, Version(*version)), buf.pointer


body = st.builds(RigidBodySample, st.integers(0, 2 ** 31 - 1), st.tuples(f32, f32, f32),
                 st.tuples(f32, f32, f32, f32), st.floats(0, 1, width=32), st.booleans())


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(version=st.sampled_from(VERSIONS), frame=st.integers(0, 2 ** 31 - 1),
       bodies=st.lists(body, max_size=12), ts=st.floats(0, 1e6, allow_nan=False),
       stamps=st.tuples(*[st.integers(0, 2 ** 63)] * 3), markers=st.booleans())
def test_frame_encode_decode_roundtrip(version, frame, bodies, ts, stamps, markers):
    pkt = encode_frame(version, frame, bodies, ts, stamps, with_markers=markers)
    msg_id, df, end = _decode(pkt, version, DataFrame)
    assert msg_id == 7
    assert df.prefix.frame_number == frame
    assert len(df.rigid_bodies) == len(bodies)
    for got, want in zip(df.rigid_bodies, bodies):
        assert got.id_num == want.id
        assert got.pos == pytest.approx(want.pos)
        assert got.rot == pytest.approx(want.quat)
        assert got.marker_error == pytest.approx(want.mean_error)
        assert got.tracking_valid == want.valid
    assert df.suffix.timestamp == ts
    assert (df.suffix.stamp_camera_mid_exposure, df.suffix.stamp_data_received,
            df.suffix.stamp_transmit) == stamps
    n_markers = 3 * sum(b.valid for b in bodies) if markers else 0
    assert len(df.labeled_markers) == n_markers
    assert sum(len(m.marker_pos_list) for m in df.marker_sets) == n_markers
    # the decoder stops at the frame params; only the end-of-data tag follows
    # (4.1: natnet 0.3 does not read the precision timestamp before the params)
    assert len(pkt) - end == (12 if version >= (4, 1) else 4)
    assert struct.unpack_from("<i", pkt, len(pkt) - 4)[0] == 0


@settings(max_examples=60, deadline=None)
@given(version=st.sampled_from(VERSIONS),
       names=st.dictionaries(st.integers(0, 10000),
                             st.text(st.characters(min_codepoint=33, max_codepoint=0x2FF), min_size=1,
                                     max_size=20), max_size=8))
def test_modeldef_and_serverinfo_decode(version, names):
    msg_id, dd, _ = _decode(encode_modeldef(version, names), version, DataDescriptions)
    assert msg_id == 5
    assert {rb.id_num: rb.name for rb in dd.rigid_bodies} == names
    assert [m.name for m in dd.marker_sets] == list(names.values())
    pkt = encode_serverinfo(version, "Motive", (2, 3, 0, 0), 10_000_000, 1511, True, "239.255.42.99")
    msg_id, info, end = _decode(pkt, version, ServerInfo)
    assert msg_id == 1 and info.application_name == "Motive"
    assert info.nat_net_protocol_version == Version(version[0], version[1], 0, 0)
    hz, port, mc = struct.unpack_from("<QHB", pkt, end)
    assert (hz, port, mc) == (10_000_000, 1511, 1)


def test_floor_poses_round_trip_through_motive_coordinates():
    from hil.sources.motive_csv import FloorTransform
    from hil.sources.natnet_live import frame_from_natnet
    poses = {"epuck1": (0.3, -0.4, 2.5), "object": (-0.45, 0.1, -0.7)}
    rbs = floor_bodies_to_natnet(poses, {"epuck1": 1, "object": 2}, lost=["object"])
    _, df, _ = _decode(encode_frame((3, 1), 5, rbs, 1.0), (3, 1), DataFrame)
    fr = frame_from_natnet(df, {1: "epuck1", 2: "object"}, FloorTransform())
    a = fr.bodies["epuck1"]
    assert a.valid and (a.x, a.y, a.yaw) == pytest.approx(poses["epuck1"], abs=1e-6)
    assert not fr.bodies["object"].valid


# ------------------------------------------------------------- live sockets
def _provider(n=3):
    k = {"i": 0}

    def provide():
        k["i"] += 1
        yaw = 0.001 * k["i"]
        return [RigidBodySample(i + 1, (0.1 * i, 0.05, -0.2), (0.0, math.sin(yaw / 2), 0.0, math.cos(yaw / 2)),
                                0.0002, True) for i in range(n)]
    return provide


def _drain(src, server, timeout_s=2.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and src.frames_received < server.frames_sent:
        time.sleep(0.02)


def test_source_receives_every_frame_with_one_keepalive_per_second():
    names = {1: "epuck1", 2: "epuck2", 3: "object"}
    with NatNetServer(_provider(), names, rate_hz=120) as srv:
        with NatNetSource(server_address=LOOPBACK, local_interface=LOOPBACK, command_port=srv.command_port,
                          connect_timeout_s=2.0, max_queue=4096) as src:
            assert src.server_name == "Motive" and src.protocol_version.startswith("3.1")
            time.sleep(2.5)
            srv._stop.set()                     # stop the stream, then count
            time.sleep(0.2)
            _drain(src, srv)
            stats = src.stats()
            ka = srv.keepalives_received
            got = []
            while (f := src.read(0.0)) is not None:
                got.append(f)
    assert srv.frames_sent > 100
    assert src.frames_received == srv.frames_sent and src.frames_dropped == 0
    assert [f.index for f in got] == list(range(got[0].index, got[0].index + len(got)))
    assert set(got[-1].bodies) == set(names.values())       # names from the model definitions
    # connect's own waiting sends a few; after that one per second (natnet's
    # update_sync sent one per poll: 774 packets/s in the issue)
    assert ka <= 2.5 * 1 + 4
    assert stats["keepalives_per_s"] < 2.0
    assert stats["frame_rate_hz"] == pytest.approx(120, rel=0.25)   # (a loaded machine lags)
    assert 0.004 <= stats["latency_s"] < 0.02  # the twin's mid-exposure -> transmit: 4 ms + encoding


def test_multicast_on_loopback():
    with NatNetServer(_provider(2), {1: "a", 2: "b"}, multicast=True, rate_hz=100) as srv:
        assert srv.data.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL) == 0
        with NatNetSource(server_address=LOOPBACK, local_interface=LOOPBACK, multicast=True,
                          command_port=srv.command_port, data_port=srv.data_port,
                          connect_timeout_s=2.0) as src:
            f = src.read(2.0)
            assert f is not None and set(f.bodies) <= {"a", "b", "1", "2"}
            time.sleep(0.5)
            assert src.stats()["mode"] == "multicast" and src.frames_received > 20
    assert srv.keepalives_received == 0       # multicast clients send none


def test_server_stops_streaming_to_a_silent_unicast_client():
    with NatNetServer(_provider(1), {1: "a"}, rate_hz=100, client_timeout_s=0.3) as srv:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind((LOOPBACK, 0))
        s.settimeout(0.5)
        s.sendto(struct.pack("<HH", 0, 5) + b"Ping\0", (LOOPBACK, srv.command_port))
        assert struct.unpack_from("<H", s.recv(65535))[0] == 1     # SERVERINFO
        time.sleep(0.6)                                             # no keep-alive
        assert srv.clients() == {}
        n = srv.frames_sent
        time.sleep(0.2)
        assert srv.frames_sent == n
        s.sendto(struct.pack("<HH", NAT_KEEPALIVE, 1) + b"\0", (LOOPBACK, srv.command_port))
        s.close()


def test_server_refuses_non_loopback_addresses():
    with pytest.raises(ValueError, match="loopback"):
        NatNetServer(_provider(), host="0.0.0.0")


def test_natnet_source_opens_from_the_lab_configuration():
    from hil.sources.factory import open_pose_source
    with NatNetServer(_provider(2), {1: "epuck1", 2: "object"}) as srv:
        cfg = parse_lab_config({
            "robots": [{"name": "e1", "rigid_body": "epuck1", "port": "/dev/ttyhil-null"}],
            "objects": [{"name": "object", "rigid_body": "object"}],
            "pose_source": {"kind": "natnet", "server_address": LOOPBACK, "local_interface": LOOPBACK,
                            "command_port": srv.command_port, "keepalive_s": 0.5}})
        src = open_pose_source(cfg)          # TypeError before (server_address vs server_ip)
        try:
            assert isinstance(src, NatNetSource) and src.keepalive_s == 0.5
            assert src.read(2.0) is not None
        finally:
            src.close()


@pytest.mark.parametrize("field,value", [("multicast_address", "10.0.0.1"), ("command_port", 0),
                                         ("keepalive_s", 0.0), ("data_port", 70000)])
def test_natnet_config_fields_are_bounded(field, value):
    with pytest.raises(LabConfigError, match=f"pose_source.{field}"):
        parse_lab_config({"pose_source": {"kind": "natnet", field: value}})
