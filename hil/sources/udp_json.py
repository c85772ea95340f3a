"""The ``udp-json`` pose source: JSON datagrams on ``host:port`` (the server
binds, the tracker or :mod:`sim_fallback.lab_sim` sends), one per frame::

    {"t": 12.3, "frame": 123, "bodies": {"epuck1": [x, y, yaw], "7": [x, y, yaw, false]}}

metres / radians in the floor frame; a 4th element ``false`` marks a body
whose tracking is lost.  Body names are tracking names (rigid-body names or
marker ids as strings), mapped to robots by the lab configuration.  With
``pose_source.key_file`` each datagram must be signed: the hex HMAC-SHA256
of the JSON under the shared key, a newline, then the JSON
(:func:`sign_pose_datagram`); unsigned, forged and replayed datagrams
(``t`` not after the last accepted one) are dropped and counted.
"""
from __future__ import annotations

import hashlib
import hmac
import json
import math
import socket
from typing import Iterator

from hil.model import BodyPose, Frame

from .base import PoseSource

MAX_DATAGRAM = 65507


def parse_pose_datagram(data: bytes) -> Frame | None:
    try:
        d = json.loads(data)
        t = float(d["t"])
        bodies = {}
        for name, v in d["bodies"].items():
            x, y, yaw = float(v[0]), float(v[1]), float(v[2])
            valid = bool(v[3]) if len(v) > 3 else True
            valid = valid and all(map(math.isfinite, (x, y, yaw)))
            bodies[str(name)] = BodyPose(x, y, yaw, valid)
        idx = d.get("frame")
        return Frame(t, bodies, int(idx) if idx is not None else None)
    except (ValueError, KeyError, TypeError, IndexError, AttributeError):
        return None


MAC_HEX_LEN = 64


def sign_pose_datagram(payload: bytes, key: bytes) -> bytes:
    """A signed pose datagram: hex HMAC-SHA256 of ``payload``, newline, payload."""
    return hmac.new(key, payload, hashlib.sha256).hexdigest().encode() + b"\n" + payload


def verify_pose_datagram(data: bytes, key: bytes) -> bytes | None:
    """The payload of a correctly signed datagram, else None."""
    mac, sep, payload = data.partition(b"\n")
    if not sep or len(mac) != MAC_HEX_LEN:
        return None
    want = hmac.new(key, payload, hashlib.sha256).hexdigest().encode()
    return payload if hmac.compare_digest(mac, want) else None


def read_pose_key(path: str) -> bytes:
    """The shared key of a signed udp-json source (a file; surrounding blanks stripped)."""
    try:
        with open(path, "rb") as f:
            key = f.read().strip()
    except OSError as e:
        raise ValueError(f"pose_source.key_file: cannot read {path!r}: {e.strerror or e}") from None
    if len(key) < 16:
        raise ValueError(f"pose_source.key_file: {path!r} holds {len(key)} bytes; use a key of at least 16")
    return key


class UdpJsonSource(PoseSource):
    """Frames from JSON datagrams on a UDP port (see module doc).

    ``key``: when given, only datagrams signed with it are accepted, each with
    a ``t`` later than the last accepted one (no replays)."""

    def __init__(self, host: str = "127.0.0.1", port: int = 5005, timeout_s: float = 0.2,
                 key: bytes | None = None):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind((host, port))
        self.sock.settimeout(timeout_s)
        self.key = key
        self.bad_datagrams = 0          # not JSON poses
        self.rejected_datagrams = 0     # unsigned, forged or replayed (signed sources)
        self._last_t = -math.inf

    def _frames(self) -> Iterator[Frame]:
        while not self._closed:
            try:
                data = self.sock.recv(MAX_DATAGRAM)
            except socket.timeout:
                continue
            except OSError:
                return
            if self.key is not None:
                data = verify_pose_datagram(data, self.key)
                if data is None:
                    self.rejected_datagrams += 1
                    continue
            f = parse_pose_datagram(data)
            if f is None:
                self.bad_datagrams += 1
                continue
            if self.key is not None:
                if not f.t > self._last_t:
                    self.rejected_datagrams += 1
                    continue
                self._last_t = f.t
            yield f

    def _close(self) -> None:
        self.sock.close()
