"""NatNet live pose source: a thin adapter over the PyPI ``natnet`` client (0.3.x).

``natnet`` (Tim Schneider's python-natnet-client, MIT, pure Python) connects
to Motive, decodes SERVERINFO, MODELDEF and FRAMEOFDATA (NatNet 2.x to 4.x)
and calls back with its own ``DataFrame`` objects.  This module turns those
into our :class:`~hil.model.Frame`:

* ``Frame.t`` is the frame suffix's timestamp (seconds, Motive's clock) and
  ``Frame.index`` the NatNet frame number; no wall-clock time is used.
* Rigid bodies are named from MODELDEF (requested on connect); until a name is
  known a body is keyed by its id as a string (``"3"``), which a
  :class:`~hil.sources.base.BodyMap` can also map.
* ``valid`` is the rigid body's tracking-valid flag (params bit 0); a zero or
  non-finite quaternion/position is also treated as lost.
* Poses go through the same :class:`~hil.sources.motive_csv.FloorTransform`
  as the CSV reader (Motive streams Y-up metres by default).

The sockets are ours, not ``natnet``'s (its ``connect`` binds the unicast
data socket and the multicast command socket to every interface, with
SO_REUSEADDR, and takes packets from anyone): the command socket is bound to
``local_interface`` (never 0.0.0.0; from the lab file with no
``local_interface``, the address this machine reaches the server from), with
no SO_REUSEADDR; unicast needs no data socket (Motive sends frames back to the
command socket); multicast binds the group address and ``data_port`` (shared
with other NatNet clients of this PC, as the SDK does), joins the group on
``local_interface`` only and, on Linux, takes no group it did not join there
(IP_MULTICAST_ALL off).  Every datagram whose sender is not the configured
server address is counted (``packets_refused``, the last sender in
``refused_from``), reported once per sender and again every 10 s (an event:
:meth:`PoseSource.alert`, a trial's event log once wired) and never decoded.
We do the CONNECT / SERVERINFO handshake ourselves and hand the client's
decoder each accepted datagram; a packet it cannot decode is counted in
:attr:`NatNetSource.decode_errors` instead of killing a receive thread.  One
background thread of ours blocks in ``select`` (no polling).  ``natnet``'s own
loops (``update_sync`` / ``run_async``) send a keep-alive per received packet
or per 0.1 s poll; we send one every ``keepalive_s`` (1 s) in unicast, none
in multicast, as the NatNet SDK does.

Frames that arrive before the model definitions (rigid-body names) are held,
up to :data:`HOLD_FRAMES` of them, and delivered, named, in order as soon as
the definitions arrive (or keyed by id once ``modeldef_wait_s`` passed with
none); frames beyond that bound are dropped and counted
(``frames_dropped_before_names``).  Frames before SERVERINFO (a multicast
stream already running) are held the same way until the version is known.

Figures (:meth:`NatNetSource.stats`): frames received / dropped, frame rate
over the last second, Motive's system latency (camera mid-exposure to
transmit, as the NatNet SDK defines it, from the frame's high-resolution
stamps and the clock frequency in SERVERINFO), keep-alives sent per second,
decode errors.

Known limits of natnet 0.3.0 (see the report in the repository history):
it prints warnings to stdout; its ``read_uint64`` uses the native ``L``
format (8 bytes on Linux, 4 on Windows, which would misread the frame
suffix's hi-res stamps and flags there; the timestamp and rigid bodies come
before them and are unaffected); another, unrelated project also imports as
``natnet``, so the import is checked.
"""
from __future__ import annotations

import math
import queue
import select
import socket
import struct
import threading
import time
from collections import deque
from typing import Callable, Iterator

from hil.model import BodyPose, Frame
from hil.sources.base import REPORT_EVERY_S, PoseSource
from hil.sources.motive_csv import FloorTransform, yaw_from_quaternion

__all__ = ["NatNetSource", "NatNetUnavailable", "NatNetConnectError", "frame_from_natnet"]


RECEIVE_BUFFER_BYTES = 4 << 20  # asked for; the kernel caps it (Linux: net.core.rmem_max)
HOLD_FRAMES = 512               # frames held back until the model definitions arrive (4 s at 120 Hz)
IP_MULTICAST_ALL = getattr(socket, "IP_MULTICAST_ALL", 49)   # Linux
NAT_CONNECT, NAT_SERVERINFO, NAT_FRAMEOFDATA, NAT_KEEPALIVE = 0, 1, 7, 10


class NatNetUnavailable(ImportError):
    """The ``natnet`` package (python-natnet-client 0.3.x) is not installed or is another project."""


class NatNetConnectError(ConnectionError):
    """Motive did not answer the NatNet CONNECT request in time."""


def _load_natnet():
    try:
        import natnet  # type: ignore
    except ImportError as exc:
        raise NatNetUnavailable(
            "NatNet live needs the PyPI package 'natnet' (python-natnet-client 0.3.x): "
            "pip install 'natnet>=0.3,<0.4'") from exc
    if not (hasattr(natnet, "NatNetClient") and hasattr(natnet, "DataFrame")):
        raise NatNetUnavailable(
            f"the 'natnet' module at {getattr(natnet, '__file__', '?')} is not "
            "python-natnet-client (a different project also imports as 'natnet'); "
            "install 'natnet>=0.3,<0.4' from PyPI")
    return natnet


def _is_loopback(host: str) -> bool:
    import ipaddress
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _is_unspecified(host: str) -> bool:
    import ipaddress
    try:
        return ipaddress.ip_address(host).is_unspecified
    except ValueError:
        return host == ""


def _resolve(host: str) -> str:
    """The IPv4 address datagrams from ``host`` carry (what the sender check compares)."""
    try:
        return socket.gethostbyname(host)
    except OSError:
        raise NatNetConnectError(f"NatNet: cannot resolve the server address {host!r}") from None


def _route_address(server: str) -> str:
    """This machine's address on the way to ``server`` (no packet is sent)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.connect((_resolve(server), 9))
            return s.getsockname()[0]
        except OSError:
            raise NatNetConnectError(f"NatNet: no route to the server {server!r}; set "
                                     "pose_source.local_interface") from None


def frame_from_natnet(df, names: dict[int, str], transform: FloorTransform) -> Frame:
    """Convert a ``natnet.DataFrame`` into a Frame (rigid bodies only)."""
    bodies = {}
    for rb in df.rigid_bodies or ():
        X, Y, Z = (float(v) for v in rb.pos)
        qx, qy, qz, qw = (float(v) for v in rb.rot)
        ok = rb.tracking_valid if rb.tracking_valid is not None else True
        vals = (X, Y, Z, qx, qy, qz, qw)
        if not all(math.isfinite(v) for v in vals) or qx == qy == qz == qw == 0.0:
            ok = False
        name = names.get(rb.id_num, str(rb.id_num))
        if ok:
            yaw_up = float(yaw_from_quaternion(qx, qy, qz, qw, transform.up_axis))
            x, y, yaw, _ = transform.to_floor(X, Y, Z, yaw_up)
            yaw = math.remainder(yaw, 2 * math.pi)
            bodies[name] = BodyPose(float(x), float(y), yaw, True)
        else:
            bodies[name] = BodyPose(math.nan, math.nan, math.nan, False)
    return Frame(float(df.suffix.timestamp), bodies, int(df.prefix.frame_number))


class NatNetSource(PoseSource):
    """Live frames from Motive over NatNet (unicast by default).

    Iterating yields frames as they arrive (oldest first, at most
    ``max_queue`` buffered; older ones are dropped when the consumer is slow)
    until :meth:`close`, or until no frame has arrived for ``idle_timeout_s``
    (if given).  :meth:`latest` returns the newest frame without blocking.

    Parameter names follow the lab configuration (``server_address``,
    ``local_interface``, ``multicast``, ``multicast_address``,
    ``command_port``, ``data_port``); ``server_ip`` / ``local_ip`` /
    ``use_multicast`` are accepted as the older spellings.
    """

    def __init__(self, server_address: str | None = None, local_interface: str | None = None, *,
                 command_port: int = 1510, data_port: int = 1511, multicast: bool | None = None,
                 multicast_address: str = "239.255.42.99",
                 transform: FloorTransform | None = None, connect_timeout_s: float = 5.0,
                 keepalive_s: float = 1.0, max_queue: int = 256,
                 idle_timeout_s: float | None = None, request_modeldef: bool = True,
                 client_factory: Callable | None = None,
                 server_ip: str | None = None, local_ip: str | None = None,
                 use_multicast: bool | None = None, clock: Callable[[], float] = time.monotonic,
                 modeldef_wait_s: float = 1.0):
        server = server_address if server_address is not None else (server_ip or "127.0.0.1")
        local = local_interface if local_interface is not None else (local_ip or "127.0.0.1")
        mc = multicast if multicast is not None else bool(use_multicast)
        if not (0.05 <= float(keepalive_s) <= 10.0):
            raise ValueError(f"keepalive_s must be in [0.05, 10] s, got {keepalive_s}")
        self.server_address, self.local_interface, self.multicast = server, local, mc
        self.command_port, self.data_port = int(command_port), int(data_port)
        self.multicast_address = multicast_address
        self.transform = transform or FloorTransform()
        self.idle_timeout_s = idle_timeout_s
        self.keepalive_s = float(keepalive_s)
        self.names: dict[int, str] = {}
        self.decode_errors = 0
        self.last_error: BaseException | None = None
        self.frames_received = 0
        self.frames_dropped = 0
        self.frames_before_names = 0          # held back until the model definitions came
        self.frames_dropped_before_names = 0  # beyond HOLD_FRAMES while waiting for them
        self.packets_refused = 0              # datagrams from another sender than the server
        self.refused_from: str | None = None
        self._refused_seen: dict[str, tuple[float, int]] = {}
        self.keepalives_sent = 0
        self._names_known = threading.Event()
        self._held: deque = deque()           # natnet DataFrames before the model definitions
        self._early: deque = deque(maxlen=HOLD_FRAMES)   # raw frame packets before SERVERINFO
        self.clock_hz: int | None = None
        self._clock = clock
        self._t_open = clock()
        self._hold_until = self._t_open + connect_timeout_s + modeldef_wait_s
        self._arrivals: deque[float] = deque(maxlen=4096)
        self._latencies: deque[float] = deque(maxlen=1024)
        self._stamps: deque[tuple[int, int, int]] = deque(maxlen=8192)
        self._q: queue.Queue[Frame] = queue.Queue(maxsize=max(1, max_queue))
        self._latest: Frame | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._server_ip = _resolve(server)
        if client_factory is None:
            nn = _load_natnet()
            client_factory = nn.NatNetClient
        self._client = client_factory(
            server_ip_address=self._server_ip, local_ip_address=local,
            multicast_address=multicast_address, command_port=self.command_port,
            data_port=self.data_port, use_multicast=mc)
        self._client.on_data_frame_received_event.handlers.append(self._on_frame)
        self._client.on_data_description_received_event.handlers.append(self._on_desc)
        self._socks = self._open_sockets()
        try:
            self._connect(connect_timeout_s)
        except BaseException:
            self._close_sockets()
            raise
        info = self._client.server_info
        self.server_name = getattr(info, "application_name", None)
        self.protocol_version = str(self._client.protocol_version)
        # frames that arrive before the model definitions (names) are held, at most
        # modeldef_wait_s: a body map keyed by rigid-body names would otherwise see
        # unnamed bodies first
        self._hold_until = clock() + (modeldef_wait_s if request_modeldef else 0.0)
        if request_modeldef:
            self._client.request_modeldef()
        self._next_keepalive = clock()
        self._thread = threading.Thread(target=self._run, name="natnet-rx", daemon=True)
        self._thread.start()

    @classmethod
    def from_config(cls, ps, **kw) -> "NatNetSource":
        """The source a lab configuration's ``pose_source`` section (kind natnet) names."""
        server = ps.server_address or ps.host
        local = ps.local_interface
        if local is None:
            local = "127.0.0.1" if _is_loopback(server) else _route_address(server)
        return cls(server_address=server, local_interface=local, multicast=ps.multicast,
                   multicast_address=ps.multicast_address, command_port=ps.command_port,
                   data_port=ps.data_port, keepalive_s=ps.keepalive_s, **kw)

    # sockets ---------------------------------------------------------------
    def _open_sockets(self) -> list:
        """Our command socket (and, multicast, data socket), bound to
        ``local_interface`` only, handed to the client for its requests; its
        decoder (private names, pinned to natnet 0.3.x)."""
        local = self.local_interface
        if _is_unspecified(local):
            raise ValueError(f"local_interface {local!r} would listen on every interface; give this "
                             "machine's address on Motive's network")
        c = self._client
        try:
            self._process = getattr(c, "_NatNetClient__process_message")
        except AttributeError:
            raise NatNetUnavailable("this 'natnet' version does not expose the decoder the adapter "
                                    "uses; install 'natnet>=0.3,<0.4'") from None
        socks = []
        try:
            cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
            socks.append(cmd)
            cmd.bind((local, 0))
            data = None
            if self.multicast:
                data = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
                socks.append(data)
                # the group's port is shared with the other NatNet clients of this PC (as the SDK does)
                data.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                data.bind((self.multicast_address, self.data_port))
                data.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP,
                                socket.inet_aton(self.multicast_address) + socket.inet_aton(local))
                try:
                    data.setsockopt(socket.IPPROTO_IP, IP_MULTICAST_ALL, 0)
                except OSError:
                    pass
        except OSError as exc:
            for sk in socks:
                sk.close()
            raise NatNetConnectError(f"NatNet: cannot bind to {local}: {exc.strerror or exc}") from None
        for sk in socks:
            sk.setblocking(False)
        setattr(c, "_NatNetClient__command_socket", cmd)
        setattr(c, "_NatNetClient__data_socket", data if data is not None else cmd)
        # a large receive buffer: at 120 Hz the default (~90 datagrams on Linux)
        # overflows when this process is starved for ~0.7 s (seen on a loaded machine)
        self.receive_buffer_bytes = []
        for sk in socks:
            try:
                sk.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
                self.receive_buffer_bytes.append(sk.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))
            except OSError:
                pass
        return socks

    def bound_addresses(self) -> list[tuple[str, int]]:
        """Where each of our sockets is bound (tests, health)."""
        return [sk.getsockname() for sk in self._socks]

    def _close_sockets(self) -> None:
        for sk in self._socks:
            try:
                sk.close()
            except OSError:
                pass

    def _connect(self, timeout_s: float) -> None:
        """CONNECT until the server's SERVERINFO arrives (only from the server address)."""
        deadline = self._clock() + timeout_s
        resend = 0.0
        while self._client.server_info is None:
            now = self._clock()
            if now >= deadline:
                raise NatNetConnectError(
                    f"no NatNet server answered at {self.server_address}:{self.command_port} within "
                    f"{timeout_s} s (is Motive streaming, unicast/multicast as configured?)")
            if now >= resend:
                try:
                    self._client.send_request(NAT_CONNECT)
                except OSError as exc:
                    self.last_error = exc
                resend = now + 0.5
            try:
                ready, _, _ = select.select(self._socks, [], [], max(0.0, min(0.05, deadline - now)))
            except (OSError, ValueError):
                raise NatNetConnectError("NatNet: sockets closed while connecting") from None
            for sk in ready:
                if self._drain(sk) is False:
                    raise NatNetConnectError("NatNet: socket error while connecting")
        for data in list(self._early):        # frames that came before the version was known
            self._early.popleft()
            self._decode(data)

    def _accept(self, addr) -> bool:
        # unicast: Motive answers and streams from its command port (a local process
        # cannot bind that one too); multicast: from its data socket, any port
        if addr[0] == self._server_ip and (self.multicast or addr[1] == self.command_port):
            return True
        self.packets_refused += 1
        self.refused_from = addr[0]
        now = self._clock()
        t_last, n_last = self._refused_seen.get(addr[0], (None, 0))
        n = n_last + 1
        if t_last is None or now - t_last >= REPORT_EVERY_S:
            self._refused_seen[addr[0]] = (now, 0)
            self.alert(f"NatNet: refused {n} packet(s) from {addr[0]}:{addr[1]}, not the configured "
                       f"server {self.server_address} (never used)")
        else:
            self._refused_seen[addr[0]] = (t_last, n)
        return False

    def _drain(self, sk) -> bool | None:
        """Read what is queued on ``sk``; False when the socket failed."""
        for _ in range(1024):    # drain what is queued, then block again
            try:
                data, addr = sk.recvfrom(65536)
            except (BlockingIOError, InterruptedError, socket.timeout):
                return None
            except OSError:
                return False
            if data and self._accept(addr):
                self._packet(data)
        return None

    # callbacks (run in our receive thread)
    def _on_desc(self, desc) -> None:
        with self._lock:
            for rb in desc.rigid_bodies or ():
                if rb.name:
                    self.names[int(rb.id_num)] = rb.name
        self._names_known.set()
        self._release_held()

    def _release_held(self) -> None:
        while self._held:
            self._deliver(self._held.popleft())

    def _on_frame(self, df) -> None:
        now = self._clock()
        self.frames_received += 1
        sx = df.suffix
        mid, tx = getattr(sx, "stamp_camera_mid_exposure", None), getattr(sx, "stamp_transmit", None)
        if mid is not None and tx is not None:
            self._stamps.append((time.monotonic_ns(), int(mid), int(tx)))
            if self.clock_hz and tx >= mid:
                self._latencies.append((tx - mid) / self.clock_hz)
        self._arrivals.append((now, float(df.suffix.timestamp)))
        if not self._names_known.is_set():
            if now < self._hold_until:
                self.frames_before_names += 1
                if len(self._held) >= HOLD_FRAMES:
                    self._held.popleft()
                    self.frames_dropped_before_names += 1
                self._held.append(df)
                return
            self._release_held()            # no definitions in time: bodies keyed by id
        self._deliver(df)

    def _deliver(self, df) -> None:
        with self._lock:
            names = dict(self.names)
        fr = frame_from_natnet(df, names, self.transform)
        self._latest = fr
        while True:
            try:
                self._q.put_nowait(fr)
                return
            except queue.Full:
                try:
                    self._q.get_nowait()
                    self.frames_dropped += 1
                except queue.Empty:
                    pass

    def _packet(self, data: bytes) -> None:
        if len(data) >= 4 and data[0] == 1 and data[1] == 0 and len(data) >= 4 + 264 + 8:
            # SERVERINFO's sSender_Server tail: the high-resolution clock frequency
            hz = struct.unpack_from("<Q", data, 4 + 264)[0]
            self.clock_hz = int(hz) if hz > 0 else None
        elif len(data) >= 2 and data[0] == NAT_FRAMEOFDATA and data[1] == 0 \
                and self._client.protocol_version is None:
            self._early.append(data)      # decodable once SERVERINFO gave the version
            return
        self._decode(data)

    def _decode(self, data: bytes) -> None:
        try:
            self._process(_packet_buffer(data))
        except Exception as exc:  # a packet natnet could not decode
            self.decode_errors += 1
            self.last_error = exc

    def _send_keepalive(self) -> None:
        try:
            self._client.send_request(NAT_KEEPALIVE)
            self.keepalives_sent += 1
        except OSError as exc:
            self.last_error = exc

    def _run(self) -> None:
        socks = list(self._socks)
        while not self._stop.is_set():
            now = self._clock()
            if not self.multicast and now >= self._next_keepalive:
                self._send_keepalive()
                self._next_keepalive = now + self.keepalive_s
            if self._held and not self._names_known.is_set() and now >= self._hold_until:
                self._release_held()
            wait = 0.1 if self.multicast else min(0.1, max(0.0, self._next_keepalive - now))
            try:
                ready, _, _ = select.select(socks, [], [], wait)
            except (OSError, ValueError):
                return  # sockets closed
            for sk in ready:
                if self._drain(sk) is False:
                    return

    # figures
    def stats(self) -> dict:
        """Frame rate (last second), Motive latency, keep-alives per second, counters."""
        now = self._clock()
        arr = list(self._arrivals)
        # Motive's frame rate: frames received in the last second over the span of
        # their own timestamps (a burst after a stall does not inflate it)
        recent = [ft for t, ft in arr if now - t <= 1.0]
        rate = None
        if len(recent) >= 2 and recent[-1] > recent[0]:
            rate = (len(recent) - 1) / (recent[-1] - recent[0])
        lat = sorted(self._latencies)
        el = max(now - self._t_open, 1e-9)
        return {"kind": "natnet", "server": self.server_name, "natnet_version": self.protocol_version,
                "address": f"{self.server_address}:{self.command_port}",
                "mode": "multicast" if self.multicast else "unicast",
                "frames_received": self.frames_received, "frames_dropped": self.frames_dropped,
                "frames_before_names": self.frames_before_names,
                "frames_dropped_before_names": self.frames_dropped_before_names,
                "packets_refused": self.packets_refused, "refused_from": self.refused_from,
                "bound": ", ".join(f"{h}:{p}" for h, p in self.bound_addresses()) if not self._closed else None,
                "decode_errors": self.decode_errors, "frame_rate_hz": rate,
                "latency_s": lat[len(lat) // 2] if lat else None,
                "latency_p99_s": lat[min(len(lat) - 1, int(0.99 * len(lat)))] if lat else None,
                "last_frame_age_s": (now - arr[-1][0]) if arr else None,
                "keepalives_sent": self.keepalives_sent, "keepalives_per_s": self.keepalives_sent / el}

    def recent_stamps(self) -> list[tuple[int, int, int]]:
        """(arrival time.monotonic_ns, mid-exposure stamp, transmit stamp) of recent frames;
        with a server on this host whose stamps are ``monotonic_ns`` ticks (the twin),
        arrival - transmit is the transport latency."""
        return list(self._stamps)

    # consumer side
    def latest(self) -> Frame | None:
        """The newest frame received so far (None before the first)."""
        return self._latest

    def read(self, timeout_s: float | None = None) -> Frame | None:
        """Next buffered frame, waiting up to ``timeout_s`` (None: forever, until closed)."""
        step = 0.05
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while not self._closed:
            try:
                wait = step if deadline is None else max(0.0, min(step, deadline - time.monotonic()))
                return self._q.get(timeout=wait)
            except queue.Empty:
                if deadline is not None and time.monotonic() >= deadline:
                    return None
        return None

    def _frames(self) -> Iterator[Frame]:
        while not self._closed:
            fr = self.read(self.idle_timeout_s)
            if fr is None:
                return
            yield fr

    def _close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        self._close_sockets()
        self._client.shutdown()


def _packet_buffer(data: bytes):
    from natnet.packet_buffer import PacketBuffer  # type: ignore
    return PacketBuffer(data)
