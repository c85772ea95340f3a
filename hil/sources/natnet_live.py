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

The client is driven from one background thread of ours with
``update_sync()`` (not ``run_async()``), so a packet it cannot decode is
counted in :attr:`NatNetSource.decode_errors` instead of killing a receive
thread.  Unicast is the default; the data socket that ``natnet`` opens in
unicast mode is bound to an ephemeral port and unused: Motive sends unicast
frames back to the command socket.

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
import threading
from typing import Callable, Iterator

from hil.model import BodyPose, Frame
from hil.sources.base import PoseSource
from hil.sources.motive_csv import FloorTransform, yaw_from_quaternion

__all__ = ["NatNetSource", "NatNetUnavailable", "NatNetConnectError", "frame_from_natnet"]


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
    """

    def __init__(self, server_ip: str = "127.0.0.1", local_ip: str = "127.0.0.1", *,
                 command_port: int = 1510, data_port: int = 1511, use_multicast: bool = False,
                 multicast_address: str = "239.255.42.99",
                 transform: FloorTransform | None = None, connect_timeout_s: float = 5.0,
                 poll_s: float = 0.001, max_queue: int = 256,
                 idle_timeout_s: float | None = None, request_modeldef: bool = True,
                 client_factory: Callable | None = None):
        self.transform = transform or FloorTransform()
        self.idle_timeout_s = idle_timeout_s
        self.names: dict[int, str] = {}
        self.decode_errors = 0
        self.last_error: BaseException | None = None
        self.frames_received = 0
        self.frames_dropped = 0
        self._poll_s = poll_s
        self._q: queue.Queue[Frame] = queue.Queue(maxsize=max(1, max_queue))
        self._latest: Frame | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        if client_factory is None:
            nn = _load_natnet()
            client_factory = nn.NatNetClient
        self._client = client_factory(
            server_ip_address=server_ip, local_ip_address=local_ip,
            multicast_address=multicast_address, command_port=command_port,
            data_port=data_port, use_multicast=use_multicast)
        self._client.on_data_frame_received_event.handlers.append(self._on_frame)
        self._client.on_data_description_received_event.handlers.append(self._on_desc)
        try:
            self._client.connect(timeout=connect_timeout_s)
        except TimeoutError:
            raise NatNetConnectError(
                f"no NatNet server answered at {server_ip}:{command_port} within "
                f"{connect_timeout_s} s (is Motive streaming, unicast/multicast as configured?)"
            ) from None
        info = self._client.server_info
        self.server_name = getattr(info, "application_name", None)
        self.protocol_version = str(self._client.protocol_version)
        if request_modeldef:
            self._client.request_modeldef()
        self._thread = threading.Thread(target=self._run, name="natnet-rx", daemon=True)
        self._thread.start()

    # callbacks (run in our receive thread)
    def _on_desc(self, desc) -> None:
        with self._lock:
            for rb in desc.rigid_bodies or ():
                if rb.name:
                    self.names[int(rb.id_num)] = rb.name

    def _on_frame(self, df) -> None:
        with self._lock:
            names = dict(self.names)
        fr = frame_from_natnet(df, names, self.transform)
        self.frames_received += 1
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

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self._client.update_sync()
            except Exception as exc:  # a packet natnet could not decode
                self.decode_errors += 1
                self.last_error = exc
            self._stop.wait(self._poll_s)

    # consumer side
    def latest(self) -> Frame | None:
        """The newest frame received so far (None before the first)."""
        return self._latest

    def read(self, timeout_s: float | None = None) -> Frame | None:
        """Next buffered frame, waiting up to ``timeout_s`` (None: forever, until closed)."""
        step = 0.05
        waited = 0.0
        while not self._closed:
            try:
                return self._q.get(timeout=step)
            except queue.Empty:
                waited += step
                if timeout_s is not None and waited >= timeout_s:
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
        self._client.shutdown()
