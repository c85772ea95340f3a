"""Write Motive-style CSV exports: :class:`MotiveCsvWriter` (incremental) and
:func:`write_motive_csv` (see :mod:`hil.sources.motive_csv`, "Writing")."""
from __future__ import annotations

import math
import os
from typing import Iterable, Sequence

from hil.model import Frame
from hil.sources.motive_floor import FloorTransform


def _csv_cell(s: str) -> str:
    s = str(s)
    if any(ch in s for ch in ',"\r\n'):
        return '"' + s.replace('"', '""') + '"'
    return s


# A recording the stack writes (a trial's poses.csv) says so in row 1: its
# poses are in the arena frame already (no floor transform) and its bodies
# are named as the trial's robots and "object" (no body map).
STACK_RECORDING_KEY = "HIL Poses"
STACK_RECORDING_VALUE = "arena frame, trial robot names"


def is_stack_recording(md) -> bool:
    """True for a recording written by the stack (:data:`STACK_RECORDING_KEY` in row 1)."""
    return md.raw.get(STACK_RECORDING_KEY) == STACK_RECORDING_VALUE


class MotiveCsvWriter:
    """Incrementally write a Motive-style 1.23 CSV export (rigid bodies, quaternions, metres).

    ``bodies``: rigid-body names in column order; ``ids``: their Motive IDs
    (default 1..n, written quoted as Motive writes GUIDs).  Each
    :meth:`write_frame` writes and flushes one row (``fsync=True`` also forces
    it to disk), so a crash keeps every row written so far.  The frame counts
    in row 1 are patched in place on :meth:`close` (row 1 is padded with
    trailing commas, as Motive pads it, to leave room).
    """

    _PAD = 24

    def __init__(self, path: str | os.PathLike, bodies: Sequence[str], *,
                 take_name: str = "hil", frame_rate_hz: float = 100.0,
                 capture_start_time: str = "1970-01-01 12.00.00.000 AM",
                 transform: FloorTransform | None = None, decimals: int = 6,
                 line_ending: str = "\r\n", ids: Sequence[str] | None = None,
                 height_m: float = 0.0, fsync: bool = False, stack: bool = False):
        if not bodies:
            raise ValueError("need at least one rigid body name")
        if len(set(bodies)) != len(bodies):
            raise ValueError(f"duplicate rigid body names in {list(bodies)!r}")
        if line_ending not in ("\r\n", "\n"):
            raise ValueError("line_ending must be '\\r\\n' or '\\n'")
        self.path = str(path)
        self.bodies = list(bodies)
        self.ids = [str(i) for i in (ids if ids is not None else range(1, len(bodies) + 1))]
        if len(self.ids) != len(self.bodies):
            raise ValueError("ids must match bodies")
        self.take_name, self.frame_rate_hz = take_name, float(frame_rate_hz)
        self.capture_start_time = capture_start_time
        self.transform = transform or FloorTransform()
        self.decimals, self.eol, self.height_m = int(decimals), line_ending, float(height_m)
        self.fsync = fsync
        self.stack = bool(stack)          # mark it as the stack's own (is_stack_recording)
        self.frames_written = 0
        self._fmt = f"{{:.{self.decimals}f}}"
        self._f = open(self.path, "wb")
        self._row1_len = None
        self._write_header()

    def _row1(self, n: int | None) -> str:
        rate = f"{self.frame_rate_hz:.6f}"
        cnt = "" if n is None else str(n)
        cells = ["Format Version", "1.23", "Take Name", _csv_cell(self.take_name), "Take Notes", "",
                 "Capture Frame Rate", rate, "Export Frame Rate", rate, "Capture Start Time",
                 _csv_cell(self.capture_start_time), "Total Frames in Take", cnt,
                 "Total Exported Frames", cnt, "Rotation Type", "Quaternion", "Length Units",
                 "Meters", "Coordinate Space", "Global"]
        if self.stack:
            cells += [STACK_RECORDING_KEY, _csv_cell(STACK_RECORDING_VALUE)]
        return ",".join(cells)

    def _write_header(self):
        r1 = self._row1(None) + "," * self._PAD
        self._row1_len = len(r1.encode("utf-8"))
        per = 8
        types = ["", "Type"] + ["Rigid Body"] * per * len(self.bodies)
        names = ["", "Name"] + [_csv_cell(n) for n in self.bodies for _ in range(per)]
        ids = ["", "ID"] + ['"' + i.replace('"', '""') + '"' for i in self.ids for _ in range(per)]
        kinds = ["", ""] + (["Rotation"] * 4 + ["Position"] * 3 + ["Mean Marker Error"]) \
            * len(self.bodies)
        axes = ["Frame", "Time (Seconds)"] + ["X", "Y", "Z", "W", "X", "Y", "Z", ""] \
            * len(self.bodies)
        lines = [r1, "", ",".join(types), ",".join(names), ",".join(ids), ",".join(kinds),
                 ",".join(axes)]
        self._f.write((self.eol.join(lines) + self.eol).encode("utf-8"))
        self._f.flush()

    def write_frame(self, frame: Frame) -> None:
        """Append one row: ``frame.index`` (or the running count) and ``frame.t``."""
        if self._f is None:
            raise ValueError("writer is closed")
        fmt, tf = self._fmt, self.transform
        idx = frame.index if frame.index is not None else self.frames_written
        cells = [str(int(idx)), fmt.format(float(frame.t))]
        for name in self.bodies:
            p = frame.bodies.get(name)
            if p is None or not p.valid or not all(map(math.isfinite, (p.x, p.y, p.yaw))):
                cells.extend([""] * 8)
                continue
            X, Y, Z, yaw_up = tf.from_floor(p.x, p.y, p.yaw, self.height_m)
            q = tf.quaternion_for_yaw(yaw_up)
            cells.extend(fmt.format(v + 0.0) for v in (*q, X, Y, Z, 0.0))
        row = ",".join(cells)
        self._f.write((row + self.eol).encode("ascii"))
        self._f.flush()
        if self.fsync:
            os.fsync(self._f.fileno())
        self.frames_written += 1

    def flush(self) -> None:
        if self._f is not None:
            self._f.flush()

    def close(self) -> None:
        """Patch the frame counts into row 1 and close."""
        if self._f is None:
            return
        try:
            r1 = self._row1(self.frames_written)
            pad = self._row1_len - len(r1.encode("utf-8"))
            if pad >= 0:
                self._f.seek(0)
                self._f.write((r1 + "," * pad).encode("utf-8"))
            self._f.flush()
        finally:
            self._f.close()
            self._f = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def write_motive_csv(path: str | os.PathLike, frames: Iterable[Frame],
                     bodies: Sequence[str] | None = None, **kwargs) -> int:
    """Write ``frames`` as a Motive-style 1.23 CSV; returns the number of rows.

    ``bodies`` defaults to the body names of the first frame (sorted).  Other
    keyword arguments go to :class:`MotiveCsvWriter`.
    """
    it = iter(frames)
    first = next(it, None)
    if bodies is None:
        if first is None:
            raise ValueError("no frames and no body names given")
        bodies = sorted(first.bodies)
    with MotiveCsvWriter(path, bodies, **kwargs) as w:
        if first is not None:
            w.write_frame(first)
            for fr in it:
                w.write_frame(fr)
        return w.frames_written
