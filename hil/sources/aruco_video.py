"""Camera images from a ``cv2.VideoCapture`` through an ArUco tracker.

``VideoFrameSource`` wraps a capture (device index, URL or video file) and yields
Frames with timestamps (file: the frame's position in the video; live: the
injected clock at grab time).  Re-exported by :mod:`hil.sources.aruco_tracker`.

A live camera is read in a thread of its own that keeps only the newest frame
(``newest_only``): a camera does not wait for its reader, so a tracker that
takes longer than a frame period (a loaded lab PC) and reads one frame after
the other would work through a queue of old frames (the socket's and FFmpeg's
buffers of an MJPEG stream, the driver's of a USB camera): seconds behind,
each stamped with the time it was read, and a trial would steer the robots on
them.  A video file is read frame by frame, none skipped.
"""
from __future__ import annotations

import os
import threading
import time
from typing import TYPE_CHECKING, Callable, Iterator

import cv2
import numpy as np

from hil.model import Frame

if TYPE_CHECKING:
    from hil.sources.aruco_tracker import ArucoTracker

__all__ = ["VideoFrameSource"]


# ------------------------------------------------------------- frame source
class VideoFrameSource:
    """Frames from a ``cv2.VideoCapture`` (device index, URL or video file)
    through an :class:`ArucoTracker`.

    Timestamps: for a video file, the frame's position in the file
    (``CAP_PROP_POS_MSEC``, falling back to index / fps); for a live camera,
    ``clock()`` read right after the frame is grabbed (default
    ``time.monotonic``; inject the trial runner's clock).

    ``newest_only`` (default: live sources yes, video files no): frames are
    grabbed in a thread as they come and :meth:`read` returns the newest one
    not yet read (waiting for it); the others are dropped (counted in
    ``frames_dropped``; ``index`` counts every frame grabbed, so a dropped
    frame leaves a gap in the indices).

    Iterating yields Frames until the capture ends; ``images()`` yields
    (t, index, image) without tracking.
    """

    def __init__(self, source, tracker: ArucoTracker, clock: Callable[[], float] | None = None,
                 width: int | None = None, height: int | None = None, fps: float | None = None,
                 fourcc: str | None = "MJPG", api_preference: int = cv2.CAP_ANY,
                 capture: "cv2.VideoCapture | None" = None, newest_only: bool | None = None):
        self.source = source
        self.tracker = tracker
        self.clock = clock or time.monotonic
        self.is_file = isinstance(source, (str, os.PathLike)) and os.path.exists(str(source))
        self._settings = (width, height, fps, fourcc, api_preference)
        self.cap = capture
        self.index = 0
        self._fps = None
        # close() from another thread must not release the capture inside a
        # grab / retrieve (FFmpeg then crashes the process)
        self._cap_lock = threading.Lock()
        self._closed = False
        self.newest_only = (not self.is_file) if newest_only is None else bool(newest_only)
        self.frames_dropped = 0
        self._cond = threading.Condition()
        self._newest = None              # the newest grabbed (t, index, image) not yet read
        self._reader: threading.Thread | None = None

    def open(self) -> "VideoFrameSource":
        self._closed = False
        if self.cap is None:
            width, height, fps, fourcc, api = self._settings
            src = self.source if isinstance(self.source, int) else str(self.source)
            self.cap = cv2.VideoCapture(src, api)
            if not self.cap.isOpened():
                raise OSError(f"cannot open video source {self.source!r}")
            if not self.is_file:
                if fourcc:
                    self.cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*fourcc))
                if width:
                    self.cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
                if height:
                    self.cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
                if fps:
                    self.cap.set(cv2.CAP_PROP_FPS, fps)
        f = self.cap.get(cv2.CAP_PROP_FPS)
        self._fps = f if f and f > 0 else None
        if self.newest_only and (self._reader is None or not self._reader.is_alive()):
            self._newest = None
            self._reader = threading.Thread(target=self._read_frames, name="camera-frames", daemon=True)
            self._reader.start()
        return self

    def close(self) -> None:
        with self._cap_lock:
            self._closed = True
            if self.cap is not None:
                self.cap.release()
                self.cap = None
        with self._cond:
            self._cond.notify_all()
        r = self._reader
        if r is not None and r is not threading.current_thread():
            r.join(2.0)

    def __enter__(self):
        return self.open()

    def __exit__(self, *exc):
        self.close()

    def read(self):
        """Next (t, index, image), or None at the end / on a failed grab (newest_only:
        the newest frame grabbed since the last read, waiting for one)."""
        if self.cap is None and not self._closed:
            self.open()
        if self._reader is None:
            return self._grab()
        with self._cond:
            while self._newest is None and self._reader.is_alive() and not self._closed:
                self._cond.wait(0.5)
            item, self._newest = self._newest, None
        return item

    def _read_frames(self) -> None:
        """The reader thread (newest_only): every frame grabbed as it comes, only the newest kept."""
        while True:
            try:
                item = self._grab()
            except (OSError, ValueError, cv2.error):
                item = None
            if item is None:
                with self._cond:
                    self._cond.notify_all()
                return
            with self._cond:
                if self._newest is not None:
                    self.frames_dropped += 1
                self._newest = item
                self._cond.notify_all()

    def _grab(self):
        """The capture's next (t, index, image), or None at the end / on a failed grab / closed."""
        with self._cap_lock:
            if self.cap is None:
                return None          # closed
            if not self.cap.grab():
                return None
            t_grab = self.clock()
            ok, image = self.cap.retrieve()
        if not ok or image is None:
            return None
        if self.is_file:
            ms = self.cap.get(cv2.CAP_PROP_POS_MSEC)
            if ms and ms > 0 or self.index == 0:
                t = (ms or 0.0) / 1000.0
            else:
                t = self.index / self._fps if self._fps else float(self.index)
        else:
            t = t_grab
        idx = self.index
        self.index += 1
        return t, idx, image

    def images(self) -> Iterator[tuple[float, int, np.ndarray]]:
        while True:
            item = self.read()
            if item is None:
                return
            yield item

    def __iter__(self) -> Iterator[Frame]:
        for t, idx, image in self.images():
            yield self.tracker.process(image, t, idx)
