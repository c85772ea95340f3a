"""A NatNet 3.x server on loopback: the lab twin's Motive.

It speaks the NatNet wire protocol (little-endian UDP, message = uint16 id,
uint16 payload size, payload) so that a NatNet client -- the project's
:class:`hil.sources.natnet_live.NatNetSource` over the PyPI ``natnet``
client -- connects to it exactly as it would to Motive:

* command socket (``command_port``): ``CONNECT`` (0, "Ping") -> ``SERVERINFO``
  (1: application name, server version, NatNet version, then the
  ``sSender_Server`` tail: high-resolution clock frequency, data port,
  multicast flag, multicast group); ``REQUEST_MODELDEF`` (4) -> ``MODELDEF``
  (5: a marker-set and a rigid-body description per body);
  ``KEEPALIVE`` (10) refreshes the client; ``REQUEST`` (2) answers
  ``FrameRate`` (float) and anything else with ``UNRECOGNIZED_REQUEST``
  (100); ``DISCONNECT`` (9) drops the client;
* data: ``FRAMEOFDATA`` (7) at ``rate_hz`` (default 120): the "all" marker
  set, rigid bodies (id, position, quaternion x y z w, mean marker error,
  params bit 0 = tracking valid), labeled markers, the frame suffix
  (timecode, timestamp in seconds since the server started, the
  high-resolution stamps camera-mid-exposure / data-received / transmit in
  ticks of ``time.monotonic_ns`` (frequency 1e9), frame params, end of data).

Unicast (default): frames go to every connected client that has been heard
from (CONNECT or KEEPALIVE) within ``client_timeout_s`` (3 s), from the
command socket, as Motive does.  Multicast: frames go to ``multicast_group``
on ``data_port`` with the outgoing interface 127.0.0.1 and TTL 0, so they
never leave the machine.  Only loopback addresses are served: binding to
another address raises, and datagrams from other addresses are ignored.

Encoders (:func:`encode_frame`, :func:`encode_modeldef`,
:func:`encode_serverinfo`) are written from the NatNet format description
(versions 3.0, 3.1, 4.0 and 4.1 -- 4.1 adds per-section byte sizes, the
asset section and a precision timestamp).

Usage::

    srv = NatNetServer(provider, names={1: "epuck1", 2: "object"}).start()
    srv.command_port  # the ephemeral port (command_port=0)
    ...
    srv.close()

``provider()`` returns the rigid bodies of the current frame as a list of
:class:`RigidBodySample` (Motive coordinates: metres, Y up).
"""
from __future__ import annotations

import ipaddress
import math
import select
import socket
import struct
import threading
import time
from dataclasses import dataclass
from typing import Callable, Iterable, Sequence

__all__ = ["NatNetServer", "RigidBodySample", "encode_frame", "encode_modeldef",
           "encode_serverinfo", "message", "NAT_CONNECT", "NAT_SERVERINFO", "NAT_REQUEST",
           "NAT_RESPONSE", "NAT_REQUEST_MODELDEF", "NAT_MODELDEF", "NAT_FRAMEOFDATA",
           "NAT_DISCONNECT", "NAT_KEEPALIVE", "NAT_UNRECOGNIZED_REQUEST", "VERSIONS"]

NAT_CONNECT = 0
NAT_SERVERINFO = 1
NAT_REQUEST = 2
NAT_RESPONSE = 3
NAT_REQUEST_MODELDEF = 4
NAT_MODELDEF = 5
NAT_REQUEST_FRAMEOFDATA = 6
NAT_FRAMEOFDATA = 7
NAT_MESSAGESTRING = 8
NAT_DISCONNECT = 9
NAT_KEEPALIVE = 10
NAT_UNRECOGNIZED_REQUEST = 100

VERSIONS = ((3, 0), (3, 1), (4, 0), (4, 1))
MAX_PACKET = 65503 - 4  # uint16 payload size, one UDP datagram
CLOCK_HZ = 1_000_000_000  # stamps are time.monotonic_ns ticks


@dataclass(frozen=True)
class RigidBodySample:
    """One rigid body of a frame, in Motive coordinates (metres; quaternion x, y, z, w)."""

    id: int
    pos: tuple[float, float, float]
    quat: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
    mean_error: float = 0.0
    valid: bool = True


# ------------------------------------------------------------------ encoders
def message(msg_id: int, payload: bytes) -> bytes:
    if len(payload) > MAX_PACKET:
        raise ValueError(f"NatNet payload of {len(payload)} bytes does not fit one packet")
    return struct.pack("<HH", msg_id, len(payload)) + payload


def _check_version(version) -> tuple[int, int]:
    v = (int(version[0]), int(version[1]))
    if v not in VERSIONS:
        raise ValueError(f"NatNet version {v} not supported (one of {VERSIONS})")
    return v


def _cstr(s: str) -> bytes:
    b = s.encode("utf-8")
    if b"\0" in b:
        raise ValueError(f"name {s!r} holds a NUL byte")
    return b + b"\0"


def _section(v, count: int, body: bytes) -> bytes:
    """A counted section of a frame; NatNet 4.1+ adds its byte size."""
    head = struct.pack("<i", count)
    if v >= (4, 1):
        head += struct.pack("<i", len(body))
    return head + body


def encode_serverinfo(version=(3, 1), app_name: str = "Motive", app_version=(2, 3, 0, 0),
                      clock_hz: int = CLOCK_HZ, data_port: int = 1511, multicast: bool = False,
                      multicast_group: str = "239.255.42.99") -> bytes:
    """SERVERINFO: name (256 bytes, NUL padded), server and NatNet versions (4 bytes
    each), then high-resolution clock frequency (uint64), data port (uint16),
    multicast flag (uint8) and group (4 bytes)."""
    v = _check_version(version)
    name = app_name.encode("utf-8")[:255].ljust(256, b"\0")
    p = name + bytes(int(c) & 0xFF for c in tuple(app_version)[:4]) + bytes([v[0], v[1], 0, 0])
    p += struct.pack("<QHB", int(clock_hz), int(data_port), 1 if multicast else 0)
    p += socket.inet_aton(multicast_group)
    return message(NAT_SERVERINFO, p)


def _body_markers(pos, spread=0.02):
    """Three marker positions around a body's centre (a rigid body's markers)."""
    x, y, z = pos
    return [(x + spread, y + 0.01, z), (x - spread, y + 0.01, z + spread),
            (x - spread, y + 0.01, z - spread)]


def encode_modeldef(version, bodies: dict[int, str], markers_per_body: int = 3) -> bytes:
    """MODELDEF: per body a marker-set description and a rigid-body description
    (name, id, parent -1, offset, its markers' positions and labels)."""
    v = _check_version(version)
    items = []
    for bid, name in bodies.items():
        ms = _cstr(name) + struct.pack("<i", markers_per_body) + b"".join(
            _cstr(f"Marker{k + 1}") for k in range(markers_per_body))
        items.append((0, ms))
        rb = _cstr(name) + struct.pack("<ii3f", int(bid), -1, 0.0, 0.0, 0.0)
        mk = _body_markers((0.0, 0.0, 0.0))[:markers_per_body]
        rb += struct.pack("<i", len(mk))
        rb += b"".join(struct.pack("<3f", *m) for m in mk)
        rb += b"".join(struct.pack("<i", k + 1) for k in range(len(mk)))
        if v >= (4, 0):
            rb += b"".join(_cstr(f"Marker{k + 1}") for k in range(len(mk)))
        items.append((1, rb))
    p = struct.pack("<i", len(items))
    for kind, body in items:
        p += struct.pack("<i", kind)
        if v >= (4, 1):
            p += struct.pack("<i", len(body))
        p += body
    return message(NAT_MODELDEF, p)


def encode_frame(version, frame_number: int, rigid_bodies: Sequence[RigidBodySample],
                 timestamp: float, stamps: tuple[int, int, int] = (0, 0, 0),
                 params: int = 0, with_markers: bool = True) -> bytes:
    """FRAMEOFDATA for NatNet 3.0 - 4.1.

    ``stamps``: camera mid-exposure, data received, transmit (high-resolution
    clock ticks).  ``with_markers``: add the "all" marker set and the labeled
    markers (three per tracked rigid body), as Motive streams them."""
    v = _check_version(version)
    rbs = list(rigid_bodies)
    mk = []
    if with_markers:
        for rb in rbs:
            if rb.valid:
                mk.extend((rb.id, k + 1, m) for k, m in enumerate(_body_markers(rb.pos)))
    p = struct.pack("<i", int(frame_number))
    ms = _cstr("all") + struct.pack("<i", len(mk)) + b"".join(struct.pack("<3f", *m) for _, _, m in mk)
    p += _section(v, 1 if with_markers else 0, ms if with_markers else b"")
    p += _section(v, 0, b"")  # legacy "other" (unlabeled) markers
    p += _section(v, len(rbs), b"".join(
        struct.pack("<i3f4ffh", int(rb.id), *rb.pos, *rb.quat, float(rb.mean_error),
                    1 if rb.valid else 0) for rb in rbs))
    p += _section(v, 0, b"")  # skeletons
    if v >= (4, 1):
        p += _section(v, 0, b"")  # assets
    p += _section(v, len(mk), b"".join(
        struct.pack("<I3ffhf", ((bid & 0xFFFF) << 16) | k, *m, 0.014, 0x04 | 0x08, 0.0002)
        for bid, k, m in mk))
    p += _section(v, 0, b"")  # force plates
    p += _section(v, 0, b"")  # devices
    tc = int(frame_number) & 0xFFFFFFFF
    p += struct.pack("<IId", tc, 0, float(timestamp))
    p += struct.pack("<QQQ", *(int(s) & 0xFFFFFFFFFFFFFFFF for s in stamps))
    if v >= (4, 1):
        sec = int(timestamp)
        p += struct.pack("<II", sec & 0xFFFFFFFF, int((timestamp - sec) * 1e9) & 0xFFFFFFFF)
    p += struct.pack("<hi", int(params), 0)  # frame params, end of data
    return message(NAT_FRAMEOFDATA, p)


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


# -------------------------------------------------------------------- server
class NatNetServer:
    """NatNet 3.x server on 127.0.0.1 (see the module docstring).

    Counters: ``frames_sent`` (frames produced and sent), ``packets_sent``
    (frame datagrams, one per client per frame in unicast), per command the
    packets received (``received``), ``keepalives_received``; ``clients()``
    lists the unicast clients with when they were last heard from."""

    def __init__(self, provider: Callable[[], Iterable[RigidBodySample]],
                 names: dict[int, str] | Callable[[], dict[int, str]] | None = None, *,
                 host: str = "127.0.0.1", command_port: int = 0, data_port: int = 0,
                 multicast: bool = False, multicast_group: str = "239.255.42.99",
                 rate_hz: float = 120.0, version=(3, 1), client_timeout_s: float = 3.0,
                 app_name: str = "Motive", app_version=(2, 3, 0, 0), with_markers: bool = True,
                 latency_s: float = 0.004, modeldef_delay_s: float = 0.0):
        if not _is_loopback(host):
            raise ValueError(f"the NatNet twin serves loopback only, not {host!r}")
        if not (1.0 <= float(rate_hz) <= 1000.0):
            raise ValueError(f"rate_hz must be in [1, 1000], got {rate_hz}")
        group = ipaddress.ip_address(multicast_group)
        if multicast and not group.is_multicast:
            raise ValueError(f"multicast_group {multicast_group!r} is not a multicast address")
        self.version = _check_version(version)
        self.provider = provider
        self._names = names or {}
        self.host = host
        self.multicast = bool(multicast)
        self.multicast_group = str(group)
        self.rate_hz = float(rate_hz)
        self.client_timeout_s = float(client_timeout_s)
        self.app_name, self.app_version = app_name, tuple(app_version)
        self.with_markers = bool(with_markers)
        self.latency_ns = int(max(0.0, latency_s) * 1e9)
        # Motive on a busy PC answers REQUEST_MODELDEF while frames already stream
        self.modeldef_delay_s = float(modeldef_delay_s)
        self.cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.cmd.bind((host, int(command_port)))
        self.command_port = self.cmd.getsockname()[1]
        self.data = None
        if self.multicast:
            self.data = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
            self.data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
            self.data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
            self.data.bind((host, 0))
            if not data_port:
                probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                probe.bind(("127.0.0.1", 0))
                data_port = probe.getsockname()[1]
                probe.close()
        self.data_port = int(data_port) if data_port else 1511
        self._clients: dict[tuple[str, int], float] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.frames_sent = 0
        self.packets_sent = 0
        self.send_errors = 0
        self.keepalives_received = 0
        self.received: dict[int, int] = {}
        self.ignored_foreign = 0
        self.t0_ns = time.monotonic_ns()
        self._threads = [threading.Thread(target=self._command_loop, name="natnet-cmd", daemon=True),
                         threading.Thread(target=self._data_loop, name="natnet-data", daemon=True)]

    # ------------------------------------------------------------ control
    @property
    def names(self) -> dict[int, str]:
        return dict(self._names() if callable(self._names) else self._names)

    def start(self) -> "NatNetServer":
        for t in self._threads:
            t.start()
        return self

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            if t.is_alive():
                t.join(2.0)
        self.cmd.close()
        if self.data is not None:
            self.data.close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()

    def clients(self) -> dict[tuple[str, int], float]:
        """Unicast clients -> seconds since last heard from."""
        now = time.monotonic()
        with self._lock:
            return {a: now - t for a, t in self._clients.items()}

    def stats(self) -> dict:
        el = (time.monotonic_ns() - self.t0_ns) / 1e9
        return {"frames_sent": self.frames_sent, "packets_sent": self.packets_sent,
                "keepalives_received": self.keepalives_received,
                "keepalives_per_s": self.keepalives_received / el if el > 0 else 0.0,
                "clients": len(self._clients), "elapsed_s": el,
                "received": dict(self.received)}

    # ----------------------------------------------------------- commands
    def _reply(self, data: bytes, addr) -> None:
        try:
            self.cmd.sendto(data, addr)
        except OSError:
            self.send_errors += 1

    def _command_loop(self) -> None:
        while not self._stop.is_set():
            try:
                r, _, _ = select.select([self.cmd], [], [], 0.1)
                if not r:
                    continue
                data, addr = self.cmd.recvfrom(65535)
            except (OSError, ValueError):
                if self._stop.is_set():
                    return
                continue
            if not _is_loopback(addr[0]):
                self.ignored_foreign += 1
                continue
            self._handle(data, addr)

    def _handle(self, data: bytes, addr) -> None:
        if len(data) < 4:
            return
        msg_id, size = struct.unpack_from("<HH", data)
        self.received[msg_id] = self.received.get(msg_id, 0) + 1
        now = time.monotonic()
        if msg_id == NAT_CONNECT:
            with self._lock:
                self._clients[addr] = now
            self._reply(encode_serverinfo(self.version, self.app_name, self.app_version, CLOCK_HZ,
                                          self.data_port, self.multicast, self.multicast_group), addr)
        elif msg_id == NAT_KEEPALIVE:
            self.keepalives_received += 1
            with self._lock:                 # (re)subscribes the sender, as a CONNECT does
                self._clients[addr] = now
        elif msg_id == NAT_REQUEST_MODELDEF:
            reply = encode_modeldef(self.version, self.names)
            if self.modeldef_delay_s > 0:
                t = threading.Timer(self.modeldef_delay_s, self._reply, (reply, addr))
                t.daemon = True
                t.start()
            else:
                self._reply(reply, addr)
        elif msg_id == NAT_REQUEST:
            text = data[4:4 + size].split(b"\0", 1)[0].decode("utf-8", "replace")
            if text.strip().lower() == "framerate":
                self._reply(message(NAT_RESPONSE, struct.pack("<f", self.rate_hz)), addr)
            else:
                self._reply(message(NAT_UNRECOGNIZED_REQUEST, b""), addr)
        elif msg_id == NAT_DISCONNECT:
            with self._lock:
                self._clients.pop(addr, None)
        elif msg_id == NAT_REQUEST_FRAMEOFDATA:
            self._reply(self._encode_now(), addr)
        else:
            self._reply(message(NAT_UNRECOGNIZED_REQUEST, b""), addr)

    # --------------------------------------------------------------- data
    def _encode_now(self) -> bytes:
        sample_ns = time.monotonic_ns()
        bodies = list(self.provider())
        ts = (sample_ns - self.t0_ns) / 1e9
        mid = sample_ns - self.latency_ns
        return encode_frame(self.version, self.frames_sent, bodies, ts,
                            (mid, sample_ns, time.monotonic_ns()), with_markers=self.with_markers)

    def _targets(self) -> list:
        if self.multicast:
            return [(self.multicast_group, self.data_port)]
        now = time.monotonic()
        with self._lock:
            for a in [a for a, t in self._clients.items() if now - t > self.client_timeout_s]:
                del self._clients[a]       # not heard from: Motive stops streaming to it
            return list(self._clients)

    def _data_loop(self) -> None:
        period = 1.0 / self.rate_hz
        nxt = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if now < nxt:
                self._stop.wait(nxt - now)
                continue
            nxt += period
            if nxt < now - 0.25:         # stalled for long: drop the missed ticks
                nxt = now + period       # (shorter stalls: catch up, keeping the rate)
            targets = self._targets()
            if not targets:
                continue
            try:
                pkt = self._encode_now()
            except Exception:            # a provider error must not kill the stream
                self.send_errors += 1
                continue
            sock = self.data if self.multicast else self.cmd
            for a in targets:
                try:
                    sock.sendto(pkt, a)
                    self.packets_sent += 1
                except OSError:
                    self.send_errors += 1
            self.frames_sent += 1


def floor_bodies_to_natnet(bodies: dict[str, tuple[float, float, float]], ids: dict[str, int],
                           transform=None, height_m: float = 0.05,
                           lost: Iterable[str] = ()) -> list[RigidBodySample]:
    """Floor poses (x, y, yaw) by tracking name -> rigid bodies in Motive
    coordinates (through the inverse of the source's floor transform)."""
    from hil.sources.motive_csv import FloorTransform
    tf = transform or FloorTransform()
    lost = set(lost)
    out = []
    for name, (x, y, yaw) in bodies.items():
        if name not in ids:
            continue
        X, Y, Z, yaw_up = tf.from_floor(x, y, yaw, height_m)
        ok = name not in lost and all(map(math.isfinite, (X, Y, Z, yaw_up)))
        q = tf.quaternion_for_yaw(yaw_up) if ok else (0.0, 0.0, 0.0, 0.0)
        out.append(RigidBodySample(int(ids[name]), (X, Y, Z) if ok else (0.0, 0.0, 0.0), q,
                                   0.0002 if ok else 0.0, ok))
    return out
