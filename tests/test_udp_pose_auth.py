"""Signed udp-json pose datagrams (pose_source.key_file), over real UDP sockets
on loopback: only frames signed with the shared key and newer than the last
accepted one reach the trial; everything else is dropped and counted."""
from __future__ import annotations

import json
import socket
import threading

import pytest
from hypothesis import given, settings, strategies as st

from hil.sources.factory import open_pose_source
from hil.sources.udp_json import UdpJsonSource, read_pose_key, sign_pose_datagram, verify_pose_datagram
from hil.lab_config import parse_lab_config
from test_server_util import free_port

KEY = b"0123456789abcdef-lab-key"


def frame(t: float, x: float = 0.1) -> bytes:
    return json.dumps({"t": t, "frame": int(t * 10), "bodies": {"epuck1": [x, 0.2, 0.3]}}).encode()


def collect(src: UdpJsonSource, n: int, timeout_s: float = 5.0) -> list:
    out: list = []
    done = threading.Event()

    def run():
        for f in src:
            out.append(f)
            if len(out) >= n:
                break
        done.set()
    th = threading.Thread(target=run, daemon=True)
    th.start()
    return out, done, th


def test_only_signed_fresh_datagrams_are_accepted():
    port = free_port(socket.SOCK_DGRAM)
    src = UdpJsonSource("127.0.0.1", port, timeout_s=0.05, key=KEY)
    out, done, th = collect(src, 2)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        send = lambda b: tx.sendto(b, ("127.0.0.1", port))
        send(frame(1.0, x=9.9))                                   # unsigned
        send(sign_pose_datagram(frame(1.0, x=9.9), b"another-key-16bytes"))   # forged
        good = sign_pose_datagram(frame(1.0), KEY)
        tampered = good.replace(b"0.1", b"0.9")                   # payload changed after signing
        send(tampered)
        send(good)
        send(good)                                                # replayed
        send(sign_pose_datagram(frame(0.5), KEY))                 # older than the last accepted
        send(sign_pose_datagram(frame(1.1, x=0.15), KEY))
        assert done.wait(5.0), f"got {len(out)} frames"
    finally:
        tx.close()
        src.close()
        th.join(2.0)
    assert [(f.t, f.bodies["epuck1"].x) for f in out] == [(1.0, 0.1), (1.1, 0.15)]
    assert src.rejected_datagrams == 5


def test_unsigned_source_still_accepts_plain_json():
    port = free_port(socket.SOCK_DGRAM)
    src = UdpJsonSource("127.0.0.1", port, timeout_s=0.05)
    out, done, th = collect(src, 1)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        tx.sendto(b"not json", ("127.0.0.1", port))
        tx.sendto(frame(2.0), ("127.0.0.1", port))
        assert done.wait(5.0)
    src.close()
    th.join(2.0)
    assert out[0].t == 2.0 and src.bad_datagrams == 1


@settings(max_examples=200, deadline=None)
@given(payload=st.binary(max_size=300), key=st.binary(min_size=16, max_size=64),
       flip=st.integers(min_value=0, max_value=10_000))
def test_sign_verify_round_trip_and_any_flipped_byte_is_rejected(payload, key, flip):
    signed = sign_pose_datagram(payload, key)
    assert verify_pose_datagram(signed, key) == payload
    i = flip % len(signed)
    bad = signed[:i] + bytes([signed[i] ^ 0x01]) + signed[i + 1:]
    assert verify_pose_datagram(bad, key) is None


def test_key_file_errors_are_clear(tmp_path):
    with pytest.raises(ValueError, match="key_file: cannot read"):
        read_pose_key(str(tmp_path / "missing"))
    short = tmp_path / "short"
    short.write_bytes(b"abc\n")
    with pytest.raises(ValueError, match="at least 16"):
        read_pose_key(str(short))
    ok = tmp_path / "key"
    ok.write_bytes(b"  " + KEY + b"\n")
    assert read_pose_key(str(ok)) == KEY


def test_lab_configuration_names_the_key_file(tmp_path):
    key = tmp_path / "pose.key"
    key.write_bytes(KEY)
    port = free_port(socket.SOCK_DGRAM)
    cfg = parse_lab_config({"pose_source": {"kind": "udp-json", "port": port, "key_file": str(key)}})
    src = open_pose_source(cfg)
    try:
        assert src.key == KEY
    finally:
        src.close()
