"""The lab twin's overhead camera as an MJPEG-over-HTTP stream on 127.0.0.1.

``GET /stream.mjpg`` answers ``multipart/x-mixed-replace`` with one JPEG per
frame, as IP cameras and ``mjpg-streamer`` do; OpenCV's ``VideoCapture``
opens the URL with its FFmpeg backend (checked with opencv-python-headless
5.x: ``cv2.VideoCapture("http://127.0.0.1:PORT/stream.mjpg", cv2.CAP_FFMPEG)``),
so the lab configuration's ``pose_source.device`` is just that URL.
``GET /snapshot.jpg`` returns the newest frame.

Frames come from ``render()`` (e.g. :class:`sim_fallback.virtual_camera.VirtualCamera`
on the plant's poses) at ``fps`` in a thread of their own, each sent
``latency_s`` after its render began (a camera's exposure -> network delay;
default 0: as soon as it is encoded), only while a client
is connected; every client gets the newest frame (a slow client skips
frames, it never delays the others).  Only loopback addresses are served.

Freshness: every frame carries the time its render *started* (the world is
read after that).  A client is only ever served frames that started after it
connected, and :meth:`MjpegStream.discard_before` (the twin's reset calls it)
drops every frame started earlier, also one still being rendered: a render
begun before a reset (while the previous trial's client was still counted)
must never reach the next trial as its first frame.

    stream = MjpegStream(lambda: cam.render(poses())).start()
    stream.url   # http://127.0.0.1:PORT/stream.mjpg
    stream.close()
"""
from __future__ import annotations

import collections
import ipaddress
import math
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Callable

import cv2
import numpy as np

__all__ = ["MjpegStream"]

BOUNDARY = "twinframe"


class MjpegStream:
    """MJPEG over HTTP on loopback (see the module docstring).

    Counters: ``frames_rendered``, ``frames_served`` (JPEGs written, all
    clients), ``clients`` (connected now); ``render_s`` the last render +
    encode time."""

    def __init__(self, render: Callable[[], np.ndarray], host: str = "127.0.0.1", port: int = 0,
                 fps: float = 30.0, quality: int = 90, path: str = "/stream.mjpg", latency_s: float = 0.0):
        try:
            loop = ipaddress.ip_address(host).is_loopback
        except ValueError:
            loop = host == "localhost"
        if not loop:
            raise ValueError(f"the camera twin serves loopback only, not {host!r}")
        if not (0.5 <= float(fps) <= 120.0):
            raise ValueError(f"fps must be in [0.5, 120], got {fps}")
        if not (10 <= int(quality) <= 100):
            raise ValueError(f"quality must be in [10, 100], got {quality}")
        if not (0.0 <= float(latency_s) <= 2.0):
            raise ValueError(f"latency_s must be in [0, 2] s, got {latency_s}")
        self.render = render
        self.latency_s = float(latency_s)   # a frame leaves this long after its render began
        self._pending: collections.deque = collections.deque()
        self.fps = float(fps)
        self.quality = int(quality)
        self.path = path
        self.frames_rendered = 0
        self.frames_served = 0
        self.render_errors = 0
        self.render_s: float | None = None
        self.clients = 0
        self._jpeg: bytes | None = None
        self._jpeg_t = -math.inf      # monotonic time the newest frame's render started
        self._not_before = -math.inf  # frames started earlier are never served (discard_before)
        self._seq = 0
        self.frames_discarded = 0
        self._cond = threading.Condition()
        self._stop = threading.Event()
        stream = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.0"

            def log_message(self, *args):  # quiet
                pass

            def do_GET(self):
                if self.path.split("?")[0] == stream.path:
                    stream._serve_stream(self)
                elif self.path.split("?")[0] == "/snapshot.jpg":
                    stream._serve_snapshot(self)
                else:
                    self.send_error(404, "try " + stream.path)

        self._http = ThreadingHTTPServer((host, int(port)), Handler)
        self._http.daemon_threads = True
        self.host, self.port = self._http.server_address[:2]
        self._threads = [threading.Thread(target=self._http.serve_forever, kwargs={"poll_interval": 0.1},
                                          name="camera-http", daemon=True),
                         threading.Thread(target=self._render_loop, name="camera-render", daemon=True)]

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}{self.path}"

    def start(self) -> "MjpegStream":
        for t in self._threads:
            t.start()
        return self

    def close(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        self._http.shutdown()
        self._http.server_close()
        for t in self._threads:
            if t.is_alive():
                t.join(2.0)

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()

    # ----------------------------------------------------------- frames
    def _encode(self) -> bytes:
        img = self.render()
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, self.quality])
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        return buf.tobytes()

    def _render_loop(self) -> None:
        period = 1.0 / self.fps
        nxt = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            while self._pending and self._pending[0][0] <= now:     # the camera's own delay
                _, t_start, jpg = self._pending.popleft()
                self._publish(t_start, jpg)
            due = self._pending[0][0] if self._pending else math.inf
            if self.clients == 0 and self._jpeg is not None:
                self._stop.wait(min(0.05, due - now))     # nobody watching: do not render
                nxt = time.monotonic()
                continue
            if now < nxt:
                self._stop.wait(min(nxt, due) - now)
                continue
            nxt = max(nxt + period, now)
            t_start = time.monotonic()      # the world is read after this instant
            t0 = time.perf_counter()
            try:
                jpg = self._encode()
            except Exception:
                self.render_errors += 1
                continue
            self.render_s = time.perf_counter() - t0
            if self.latency_s > 0:
                self._pending.append((t_start + self.latency_s, t_start, jpg))
            else:
                self._publish(t_start, jpg)

    def _publish(self, t_start: float, jpg: bytes) -> None:
        with self._cond:
            if t_start < self._not_before:       # begun before a reset: never served
                self.frames_discarded += 1
                return
            self._jpeg, self._jpeg_t = jpg, t_start
            self._seq += 1
            self.frames_rendered += 1
            self._cond.notify_all()

    def discard_before(self, t: float | None = None) -> None:
        """Never serve a frame whose render started before monotonic time ``t``
        (default: now), including the cached one and one being rendered."""
        with self._cond:
            self._not_before = max(self._not_before, time.monotonic() if t is None else float(t))
            if self._jpeg_t < self._not_before:
                self._jpeg, self._jpeg_t = None, -math.inf

    def _wait_frame(self, after: int, not_before: float, timeout_s: float = 2.0):
        """(seq, jpeg) of a frame newer than ``after`` whose render started at or
        after ``not_before``; jpeg None on timeout / stop."""
        with self._cond:
            ok = self._cond.wait_for(lambda: (self._seq > after and self._jpeg is not None
                                              and self._jpeg_t >= not_before) or self._stop.is_set(),
                                     timeout_s)
            if not ok or self._stop.is_set():
                return after, None
            return self._seq, self._jpeg

    def _count(self, d: int) -> None:
        with self._cond:
            self.clients += d

    def _serve_snapshot(self, h) -> None:
        t_client = time.monotonic()
        self._count(1)
        try:
            with self._cond:
                seq = self._seq
            _, jpg = self._wait_frame(seq, t_client)
        finally:
            self._count(-1)
        if jpg is None:
            h.send_error(503, "no frame yet")
            return
        h.send_response(200)
        h.send_header("Content-Type", "image/jpeg")
        h.send_header("Content-Length", str(len(jpg)))
        h.end_headers()
        h.wfile.write(jpg)

    def _serve_stream(self, h) -> None:
        h.send_response(200)
        h.send_header("Content-Type", f"multipart/x-mixed-replace; boundary={BOUNDARY}")
        h.send_header("Cache-Control", "no-cache")
        h.end_headers()
        # every frame this client gets was begun after it connected: the cached one
        # may be from before a reset (while nobody watched), and so may one being
        # rendered for a client that is just going away
        t_client = time.monotonic()
        self._count(1)
        with self._cond:
            seq = self._seq
        try:
            while not self._stop.is_set():
                seq, jpg = self._wait_frame(seq, t_client)
                if jpg is None or self._stop.is_set():
                    continue
                h.wfile.write(f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\n"
                              f"Content-Length: {len(jpg)}\r\n\r\n".encode() + jpg + b"\r\n")
                h.wfile.flush()
                self.frames_served += 1
        except (BrokenPipeError, ConnectionResetError, OSError):
            pass
        finally:
            self._count(-1)
