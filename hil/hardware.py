"""Hardware-side plumbing for the server: the configured pose source, the
configured robots' links, and "stop every configured robot".

Pose sources a lab configuration can name (``pose_source.kind``):

* ``udp-json``: JSON datagrams on ``host:port`` (the server binds, the
  tracker or :mod:`sim_fallback.lab_sim` sends), one per frame::

      {"t": 12.3, "frame": 123, "bodies": {"epuck1": [x, y, yaw], "7": [x, y, yaw, false]}}

  metres / radians in the floor frame; a 4th element ``false`` marks a body
  whose tracking is lost.  Body names are tracking names (rigid-body names or
  marker ids as strings), mapped to robots by the lab configuration.  With
  ``pose_source.key_file`` each datagram must be signed: the hex HMAC-SHA256
  of the JSON under the shared key, a newline, then the JSON
  (:func:`sign_pose_datagram`); unsigned, forged and replayed datagrams
  (``t`` not after the last accepted one) are dropped and counted.
* ``natnet``: Motive over NatNet (:class:`hil.sources.natnet_live.NatNetSource`).
* ``camera``: the overhead camera (``pose_source.device``: an index, URL or
  video file) through the ArUco tracker, with the intrinsics and floor
  homography files named in ``camera:`` (``hil calibrate camera|arena``),
  each robot's ``marker_id`` and ``marker_mount``, and the object's
  ``marker_id``.

:class:`LatestFrame` keeps the newest frame from a source's thread and
hands it to the trial runner; when no frame has arrived for
``stale_after_s`` it returns an empty frame whose time runs on, so the runner
marks every robot stale and commands zero (never acting on a frozen pose).
"""
from __future__ import annotations

import hashlib
import hmac
import json
import math
import socket
import threading
import time
from typing import Iterator

from .lab_config import LabConfig, RobotModel
from .model import BodyPose, Frame
from .sources.base import BodyMap, PoseSource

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


def open_pose_source(cfg: LabConfig) -> PoseSource:
    ps = cfg.pose_source
    if ps.kind == "udp-json":
        return UdpJsonSource(ps.host, ps.port, key=read_pose_key(ps.key_file) if ps.key_file else None)
    if ps.kind == "natnet":
        from .sources.natnet_live import NatNetSource
        return NatNetSource.from_config(ps)
    if ps.kind == "camera":
        return open_camera_source(cfg)
    raise ValueError("the lab configuration has no pose source (pose_source.kind is 'none')")


class CameraPoseSource(PoseSource):
    """Frames of the overhead camera tracked by ArUco, as a pose source."""

    def __init__(self, video):
        super().__init__()
        self.video = video

    def _frames(self) -> Iterator[Frame]:
        yield from self.video

    def _close(self) -> None:
        self.video.close()


def open_camera_source(cfg: LabConfig) -> PoseSource:
    """The camera pose source a lab configuration describes (tracking names:
    marker ids as strings, as the body map expects); dictionary and marker
    sizes from ``markers:`` (:func:`hil.sources.aruco_tracker.tracker_from_lab_config`)."""
    from .sources.aruco_tracker import VideoFrameSource, tracker_from_lab_config

    ps, cam = cfg.pose_source, cfg.camera
    if not ps.device:
        raise ValueError("pose_source.device: the camera source needs a device index, URL or video file")
    if cam is None or not cam.intrinsics or not cam.floor:
        raise ValueError("camera.intrinsics and camera.floor: the camera source needs both calibration "
                         "files (hil calibrate camera / hil calibrate arena)")
    tracker = tracker_from_lab_config(cfg)
    device = int(ps.device) if ps.device.isdigit() else ps.device
    return CameraPoseSource(VideoFrameSource(device, tracker).open())


class LatestFrame:
    """The newest frame of a pose source, read in a background thread, mapped to roles."""

    def __init__(self, source: PoseSource, body_map: BodyMap, stale_after_s: float = 0.5,
                 monotonic=time.monotonic):
        self.source, self.map, self.stale_after_s = source, body_map, float(stale_after_s)
        self._mono = monotonic
        self._lock = threading.Lock()
        self._latest: Frame | None = None
        self._recv_t = 0.0
        self.frames_received = 0
        self._thread = threading.Thread(target=self._run, name="pose-source", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            for f in self.source:
                f = self.map.apply(f)
                with self._lock:
                    self._latest, self._recv_t = f, self._mono()
                    self.frames_received += 1
        except (ValueError, OSError):
            pass

    def wait_first(self, timeout_s: float) -> bool:
        deadline = self._mono() + timeout_s
        while self._mono() < deadline:
            if self._latest is not None:
                return True
            time.sleep(0.01)
        return False

    def __call__(self) -> Frame:
        with self._lock:
            f, recv = self._latest, self._recv_t
        now = self._mono()
        if f is None:
            return Frame(0.0, {})
        age = now - recv
        if age > self.stale_after_s:
            # Nothing new: time runs on without bodies, so the runner sees stale poses.
            return Frame(f.t + age, {})
        return f

    def close(self) -> None:
        self.source.close()
        self._thread.join(1.0)


# ----------------------------------------------------------------------- links
def open_robot_links(robots: list[RobotModel], connect_timeout_s: float = 5.0, **opts):
    """Open a link per configured robot and wait until all are connected.

    Returns a :class:`~hil.epuck_link.LinkGroup`; raises ConnectionError (after
    closing every link, which sends stop) when one does not connect."""
    from .epuck_link import LinkGroup, open_link
    links = []
    try:
        for r in robots:
            links.append(open_link(r.port, r.protocol, r.name, require_exists=False, **opts))
        group = LinkGroup(links)
        if not group.wait_connected(connect_timeout_s):
            raise ConnectionError("robots did not connect: " + ", ".join(
                f"{n} {s}" for n, s in group.states().items() if s != "connected"))
        return group
    except BaseException:
        for ln in links:
            ln.close(wait=False)
        for ln in links:
            ln.join(1.0)
        raise


def stop_robots(robots: list[RobotModel], timeout_s: float = 2.0) -> dict[str, bool]:
    """Open each robot's link, send stop, close: {name: stop acknowledged}.

    Robots are handled in parallel; a robot that cannot be reached is False."""
    from .epuck_link import open_link
    out: dict[str, bool] = {}

    def one(r: RobotModel):
        try:
            link = open_link(r.port, r.protocol, r.name, require_exists=False, keepalive_s=None)
        except Exception:
            out[r.name] = False
            return
        try:
            ok = link.wait_connected(timeout_s)   # connecting sends and acks a STOP first
            out[r.name] = bool(ok and link.stop(wait_ack=True, timeout_s=0.5))
        finally:
            link.close(timeout_s=1.0)

    threads = [threading.Thread(target=one, args=(r,), daemon=True) for r in robots]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout_s + 2.0)
    for r in robots:
        out.setdefault(r.name, False)
    return out


def ping_robot(r: RobotModel, timeout_s: float = 2.0) -> dict:
    """Open the robot's link, exchange a stop and a battery poll, close; the link's health."""
    from .epuck_link import open_link
    t0 = time.monotonic()
    link = open_link(r.port, r.protocol, r.name, require_exists=False, keepalive_s=0.05)
    try:
        ok = link.wait_connected(timeout_s)
        if ok:
            link.stop(wait_ack=True, timeout_s=0.5)
            deadline = time.monotonic() + 0.5
            while time.monotonic() < deadline and link.health().get("battery_raw") is None:
                time.sleep(0.02)
        h = link.health()
        h["reachable"] = bool(ok)
        h["ping_s"] = time.monotonic() - t0
        return h
    finally:
        link.close(timeout_s=1.0)
