"""The newest frame of a pose source for a trial on wall time, and the
marker-mount correction.

:class:`LatestFrame` keeps the newest frame from a source's thread and
hands it to the trial runner; when no frame has arrived for
``stale_after_s`` it returns an empty frame whose time runs on, so the runner
marks every robot stale and commands zero (never acting on a frozen pose).

:class:`MountCorrection` turns a tracked marker's (or rigid body's) floor
pose into the robot's wheel-axis pose with the mount ``hil calibrate robots``
measured: ``yaw = yaw_marker - heading_offset``, ``(x, y) = p_marker -
R(yaw) (offset_x, offset_y)``.
"""
from __future__ import annotations

import math
import threading
import time
from typing import Mapping

from hil.model import BodyPose, Frame

from .base import BodyMap, PoseSource

__all__ = ["LatestFrame", "MountCorrection"]


class MountCorrection:
    """Role -> marker mount; :meth:`apply` corrects a role-named frame."""

    def __init__(self, mounts: Mapping | None = None):
        self.mounts = dict(mounts or {})

    def __bool__(self) -> bool:
        return bool(self.mounts)

    def pose(self, role: str, p: BodyPose) -> BodyPose:
        m = self.mounts.get(role)
        if m is None:
            return p
        yaw = p.yaw - m.heading_offset_rad
        c, s = math.cos(yaw), math.sin(yaw)
        x = p.x - (c * m.offset_x_m - s * m.offset_y_m)
        y = p.y - (s * m.offset_x_m + c * m.offset_y_m)
        yaw = math.atan2(math.sin(yaw), math.cos(yaw))
        return BodyPose(x, y, yaw, p.valid)

    def apply(self, frame: Frame) -> Frame:
        if not self.mounts:
            return frame
        bodies = {n: self.pose(n, p) for n, p in frame.bodies.items()}
        return Frame(frame.t, bodies, frame.index)


class LatestFrame:
    """The newest frame of a pose source, read in a background thread, mapped to roles."""

    def __init__(self, source: PoseSource, body_map: BodyMap, stale_after_s: float = 0.5,
                 monotonic=time.monotonic, correction: MountCorrection | None = None):
        self.source, self.map, self.stale_after_s = source, body_map, float(stale_after_s)
        self.correction = correction or MountCorrection()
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
                f = self.correction.apply(self.map.apply(f))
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

    def wait_for(self, accept, timeout_s: float, poll_s: float = 0.01) -> Frame | None:
        """The newest frame once ``accept(frame)`` is true for it (checked as frames
        arrive), or None when none is within ``timeout_s``."""
        deadline = self._mono() + timeout_s
        seen = -1
        while True:
            with self._lock:
                f, n = self._latest, self.frames_received
            if f is not None and n != seen:
                seen = n
                if accept(f):
                    return f
            if self._mono() >= deadline:
                return None
            time.sleep(poll_s)

    def newest(self) -> Frame | None:
        """The newest frame received (None before the first), however old."""
        with self._lock:
            return self._latest

    def newest_received(self) -> tuple[Frame | None, float]:
        """The newest frame and when it was received (``monotonic`` time; 0 before the first)."""
        with self._lock:
            return self._latest, self._recv_t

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
