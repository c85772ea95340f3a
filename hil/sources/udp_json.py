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

The port is bound exclusively (no SO_REUSEADDR: on Linux another socket,
with or without SO_REUSEADDR / SO_REUSEPORT, on this address or on 0.0.0.0,
cannot bind it while the source holds it), never on 0.0.0.0.  Datagrams are
taken only from senders on the lab's host allow-list (loopback, plus
``allow.hosts``); others are dropped, counted (``refused_datagrams``) and
reported.  One sender feeds the stream: while it has sent within
:data:`SENDER_HOLD_S`, datagrams from a second sender (another address or
port: a second tracker or lab twin) are dropped, counted
(``other_sender_datagrams``) and reported, so two worlds never mix; a new
sender takes over once the first has been silent that long (reported too).
An unsigned stream (no key) is reported when the source opens.  Reports are
:meth:`~hil.sources.base.PoseSource.alert` (a trial's events) and
:meth:`UdpJsonSource.stats` (the trial's status and the health panel).
"""
from __future__ import annotations

import hashlib
import hmac
import json
import logging
import math
import socket
import time
from typing import Iterable, Iterator

from hil.device_policy import check_bind_host, check_host
from hil.model import BodyPose, Frame

from .base import REPORT_EVERY_S, PoseSource

MAX_DATAGRAM = 65507
SENDER_HOLD_S = 1.0      # the current sender keeps the stream while it sent within this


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
    a ``t`` later than the last accepted one (no replays).  ``allowed_hosts``:
    senders beyond loopback (addresses, networks, names; the lab's ``allow.hosts``)."""

    def __init__(self, host: str = "127.0.0.1", port: int = 5005, timeout_s: float = 0.2,
                 key: bytes | None = None, allowed_hosts: Iterable[str] = (),
                 clock=time.monotonic):
        self.allowed_hosts = tuple(allowed_hosts)
        check_bind_host(host, self.allowed_hosts, "pose_source.host")
        self.host, self.port = host, int(port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind((host, port))      # exclusive: no SO_REUSEADDR
        except OSError as e:
            self.sock.close()
            raise OSError(e.errno, f"udp-json pose port {host}:{port}: cannot bind it "
                                   f"({e.strerror or e}; another process holds it?)") from None
        self.sock.settimeout(timeout_s)
        self.key = key
        self._clock = clock
        self.bad_datagrams = 0          # not JSON poses
        self.rejected_datagrams = 0     # unsigned, forged or replayed (signed sources)
        self.refused_datagrams = 0      # from a sender not on the allow-list
        self.other_sender_datagrams = 0  # from a second sender while the first one streams
        self.frames = 0
        self.sender: tuple[str, int] | None = None
        self._sender_t = -math.inf
        self._allowed_cache: dict[str, bool] = {}
        self._reported: dict[tuple, tuple[float, int]] = {}
        self._last_t = -math.inf
        if key is None:
            msg = (f"udp-json: the pose stream on {host}:{port} is unsigned (no pose_source.key_file): any "
                   "process that can send to it from an allowed address can move the poses")
            self.alert(msg)      # a trial's events and the log below (never stderr: CLI output stays one line)
            logging.getLogger(__name__).info(msg)

    # checks ----------------------------------------------------------------
    def _report(self, what: tuple, text) -> None:
        now = self._clock()
        t_last, n = self._reported.get(what, (None, 0))
        n += 1
        if t_last is None or now - t_last >= REPORT_EVERY_S:
            self._reported[what] = (now, 0)
            self.alert(text(n))
        else:
            self._reported[what] = (t_last, n)

    def _allowed(self, addr) -> bool:
        ok = self._allowed_cache.get(addr[0])
        if ok is None:
            try:
                check_host(addr[0], self.allowed_hosts)
                ok = True
            except ValueError:
                ok = False
            if len(self._allowed_cache) < 1024:
                self._allowed_cache[addr[0]] = ok
        if not ok:
            self.refused_datagrams += 1
            self._report(("refused", addr[0]), lambda n: (
                f"udp-json: refused {n} datagram(s) from {addr[0]}:{addr[1]}, not on the lab's host "
                "allow-list (never used)"))
        return ok

    def _one_sender(self, addr) -> bool:
        now = self._clock()
        if self.sender is None or addr == self.sender:
            self.sender, self._sender_t = addr, now
            return True
        if now - self._sender_t > SENDER_HOLD_S:
            old = self.sender
            self.alert(f"udp-json: pose sender changed from {old[0]}:{old[1]} to {addr[0]}:{addr[1]} "
                       f"(the first was silent for {now - self._sender_t:.1f} s)")
            self.sender, self._sender_t = addr, now
            return True
        self.other_sender_datagrams += 1
        cur = self.sender
        self._report(("other", addr), lambda n: (
            f"udp-json: a second sender {addr[0]}:{addr[1]} on the pose port while {cur[0]}:{cur[1]} "
            f"streams: {n} datagram(s) dropped (two trackers or twins would mix two worlds)"))
        return False

    def _frames(self) -> Iterator[Frame]:
        while not self._closed:
            try:
                data, addr = self.sock.recvfrom(MAX_DATAGRAM)
            except socket.timeout:
                continue
            except OSError:
                return
            if not self._allowed(addr):
                continue
            if self.key is not None:
                data = verify_pose_datagram(data, self.key)
                if data is None:
                    self.rejected_datagrams += 1
                    continue
            f = parse_pose_datagram(data)
            if f is None:
                self.bad_datagrams += 1
                continue
            if not self._one_sender(addr):
                continue
            if self.key is not None:
                if not f.t > self._last_t:
                    self.rejected_datagrams += 1
                    continue
                self._last_t = f.t
            self.frames += 1
            yield f

    def stats(self) -> dict:
        """Counters for the trial's status and the health panel."""
        return {"kind": "udp-json", "address": f"{self.host}:{self.port}", "signed": self.key is not None,
                "frames": self.frames, "bad_datagrams": self.bad_datagrams,
                "rejected_datagrams": self.rejected_datagrams, "refused_datagrams": self.refused_datagrams,
                "other_sender_datagrams": self.other_sender_datagrams,
                "sender": f"{self.sender[0]}:{self.sender[1]}" if self.sender else None}

    def _close(self) -> None:
        self.sock.close()
