"""OptiTrack Motive CSV exports: streaming reader (a :class:`PoseSource`) and writer.

Reading
-------
:class:`MotiveCsvSource` reads Motive CSV format versions 1.21 to 1.25.  Columns
are found from the header rows (Type, Name, ID, optional Parent, the
Rotation/Position row and the axis row), never by position: 1.21's unlabelled
header rows, 1.23's ``,Type`` / ``,Name`` / ``,ID`` labels, an extra ``Parent``
row and a leading ``TimeCode`` column are all accepted.  The data rows are
streamed in chunks of ``chunk_lines`` lines (a large take is never loaded whole);
chunks are parsed by pyarrow's streaming CSV reader (in a worker thread, a block
ahead), falling back, chunk by chunk, to an exact line-by-line parse for
anything Arrow cannot read (blank or comma-only lines, quoted cells, rows of
another width, TimeCode columns, errors), so that errors report the line and
column of what cannot be read (:class:`MotiveCsvError`).  Both paths give
identical frames.

* Rigid bodies become ``Frame.bodies[name] = BodyPose(x, y, yaw, valid)``.
  A rigid body with any blank pose cell (Motive writes lost tracking as blank
  cells) is ``valid=False`` with NaN coordinates.
* Rotations: quaternion (X, Y, Z, W; W = -1 identity is the same rotation) or
  Euler angles in degrees (``Rotation Type`` ``XYZ``, ``ZYX``, ...; the order
  string names intrinsic rotations, R = R_a R_b R_c for order ``abc``).
* ``Length Units`` Meters, Centimeters or Millimeters; output is metres.
* Markers (``Marker``, ``Rigid Body Marker``, ``Bone Marker``, ``Unlabeled``)
  are optional point data: with ``include_points=True`` frames are
  :class:`MotiveFrame` (a ``Frame`` subclass) with ``markers`` and
  ``rigid_body_markers`` dicts of name -> (x, y, height) in floor metres, or
  None when blank.
* ``Frame.t`` is the file's time column, ``Frame.index`` its frame number
  (exports may be non-contiguous; nothing is renumbered).

Floor frame (:class:`FloorTransform`)
-------------------------------------
Motive is Y-up and right-handed: the floor is the X-Z plane.  By default
floor x = Motive X, floor y = -Motive Z (so that x, y, up form a right-handed
frame), height = Motive Y, and yaw is the heading of the body's local +X axis
projected on the floor, about the up axis, counter-clockwise positive seen from
above.  A rotation about +Y by theta therefore reads as yaw = theta.  Optional
``scale``, ``rotation_rad`` and ``offset_x_m/offset_y_m`` then map that into the
arena frame: p_arena = offset + scale * R(rotation) p_floor, yaw_arena = yaw +
rotation.  ``up_axis="Z"`` handles Z-up exports (floor x = X, y = Y).

Writing
-------
:class:`MotiveCsvWriter` (incremental: one ``write_frame`` per tick, flushed
so a crash keeps every row written so far) and :func:`write_motive_csv` write
a Motive-style format 1.23 export: rigid bodies, quaternions, metres, CRLF line
ends (as Motive on Windows writes them), header rows laid out like Motive's.
Precision: ``decimals`` (default 6) decimals for time, positions and
quaternion components, so reading back gives time and positions exactly to
1e-6 (to the written decimal, error <= 5e-7 for the default transform) and yaw
within about 1.5e-6 rad (from the rounded quaternion).  Invalid bodies are
written as blank cells.  ``Mean Marker Error`` is written as 0.
"""
from __future__ import annotations

import csv
import io
import itertools
import math
import os
import queue
import re
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Iterable, Iterator, Sequence

import numpy as np

from hil.model import BodyPose, Frame
from hil.sources.base import Clock, PoseSource

__all__ = [
    "MotiveCsvError", "FloorTransform", "MotiveFrame", "ColumnGroup", "MotiveMetadata",
    "PoseBlock", "MotiveCsvSource", "read_motive_metadata", "MotiveCsvWriter",
    "write_motive_csv", "yaw_from_quaternion", "yaw_from_euler",
]

# ------------------------------------------------------------------- errors
class MotiveCsvError(ValueError):
    """A Motive CSV that cannot be read; names the file, 1-based line and column."""

    def __init__(self, message: str, path: str | os.PathLike | None = None,
                 line: int | None = None, column: int | None = None):
        self.reason = message
        self.path = str(path) if path is not None else None
        self.line = line
        self.column = column
        where = self.path or "<motive csv>"
        if line is not None:
            where += f", line {line}"
        if column is not None:
            where += f", column {column}"
        super().__init__(f"{where}: {message}")


# ------------------------------------------------------------ floor mapping
_UNIT_SCALE = {"meters": 1.0, "metres": 1.0, "m": 1.0, "centimeters": 0.01,
               "centimetres": 0.01, "cm": 0.01, "millimeters": 0.001,
               "millimetres": 0.001, "mm": 0.001}


@dataclass(frozen=True)
class FloorTransform:
    """Motive coordinates -> arena floor frame (see the module docstring)."""

    up_axis: str = "Y"
    offset_x_m: float = 0.0
    offset_y_m: float = 0.0
    rotation_rad: float = 0.0
    scale: float = 1.0

    def __post_init__(self):
        if self.up_axis not in ("Y", "Z"):
            raise ValueError(f"up_axis must be 'Y' or 'Z', got {self.up_axis!r}")
        if not (self.scale > 0 and math.isfinite(self.scale)):
            raise ValueError(f"scale must be positive, got {self.scale}")

    @classmethod
    def from_dict(cls, d: dict | None) -> "FloorTransform":
        return cls(**(d or {}))

    def floor_xy_h(self, X, Y, Z):
        """Motive position (metres) -> floor (x, y) before offset/rotation, and height."""
        if self.up_axis == "Y":
            return X, -Z, Y
        return X, Y, Z

    def to_floor(self, X, Y, Z, yaw_up):
        """Motive position (metres) and yaw about the up axis -> arena (x, y, yaw, height)."""
        fx, fy, h = self.floor_xy_h(X, Y, Z)
        c, s, k = math.cos(self.rotation_rad), math.sin(self.rotation_rad), self.scale
        x = self.offset_x_m + k * (c * fx - s * fy)
        y = self.offset_y_m + k * (s * fx + c * fy)
        return x, y, yaw_up + self.rotation_rad, h

    def from_floor(self, x, y, yaw, height=0.0):
        """Inverse of :meth:`to_floor`: arena pose -> Motive (X, Y, Z, yaw about up)."""
        c, s, k = math.cos(self.rotation_rad), math.sin(self.rotation_rad), self.scale
        dx, dy = x - self.offset_x_m, y - self.offset_y_m
        fx = (c * dx + s * dy) / k
        fy = (-s * dx + c * dy) / k
        yaw_up = yaw - self.rotation_rad
        if self.up_axis == "Y":
            return fx, height, -fy, yaw_up
        return fx, fy, height, yaw_up

    def quaternion_for_yaw(self, yaw_up):
        """Quaternion (x, y, z, w) of a pure rotation by ``yaw_up`` about the up axis."""
        s, c = math.sin(yaw_up / 2.0), math.cos(yaw_up / 2.0)
        return (0.0, s, 0.0, c) if self.up_axis == "Y" else (0.0, 0.0, s, c)


def yaw_from_quaternion(qx, qy, qz, qw, up_axis: str = "Y"):
    """Yaw about the up axis of the body's local +X axis (vectorised, scale-invariant)."""
    r00 = qw * qw + qx * qx - qy * qy - qz * qz
    if up_axis == "Y":
        r20 = 2.0 * (qx * qz - qw * qy)
        return np.arctan2(-r20, r00)
    r10 = 2.0 * (qx * qy + qw * qz)
    return np.arctan2(r10, r00)


def _axis_rot(axis: str, a):
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    if axis == "X":
        m = [[o, z, z], [z, c, -s], [z, s, c]]
    elif axis == "Y":
        m = [[c, z, s], [z, o, z], [-s, z, c]]
    else:
        m = [[c, -s, z], [s, c, z], [z, z, o]]
    return np.moveaxis(np.array(m, dtype=float), (0, 1), (-2, -1))


def yaw_from_euler(ex_deg, ey_deg, ez_deg, order: str = "XYZ", up_axis: str = "Y"):
    """Yaw from Euler angles in degrees about X, Y, Z, composed as R = R_a R_b R_c for
    ``order`` = "abc" (intrinsic rotations in that order)."""
    ang = {"X": np.radians(np.asarray(ex_deg, float)),
           "Y": np.radians(np.asarray(ey_deg, float)),
           "Z": np.radians(np.asarray(ez_deg, float))}
    r = _axis_rot(order[0], ang[order[0]]) @ _axis_rot(order[1], ang[order[1]]) \
        @ _axis_rot(order[2], ang[order[2]])
    if up_axis == "Y":
        return np.arctan2(-r[..., 2, 0], r[..., 0, 0])
    return np.arctan2(r[..., 1, 0], r[..., 0, 0])


# ------------------------------------------------------------ data classes
@dataclass(frozen=True)
class MotiveFrame(Frame):
    """A Frame with optional marker points: name -> (x, y, height) floor metres, or None."""

    markers: dict = field(default_factory=dict)
    rigid_body_markers: dict = field(default_factory=dict)


@dataclass(frozen=True)
class ColumnGroup:
    """One asset's columns: (kind, axis) -> 0-based column index."""

    type: str
    name: str
    id: str
    parent: str
    columns: dict

    def col(self, kind: str, axis: str) -> int | None:
        return self.columns.get((kind, axis))


@dataclass(frozen=True)
class MotiveMetadata:
    """What the header says.  ``raw`` holds every key/value pair of row 1."""

    path: str
    format_version: str
    take_name: str | None
    capture_frame_rate: float | None
    export_frame_rate: float | None
    capture_start_time: str | None
    total_frames_in_take: int | None
    total_exported_frames: int | None
    rotation_type: str
    length_units: str
    coordinate_space: str | None
    raw: dict
    rigid_bodies: tuple[str, ...]
    rigid_body_markers: tuple[str, ...]
    markers: tuple[str, ...]
    groups: tuple[ColumnGroup, ...]
    has_timecode: bool
    n_columns: int
    header_lines: int  # number of lines before the first data row
    bones: tuple[str, ...] = ()   # skeleton bones (Type "Bone"): poses like rigid bodies

    def describe(self) -> str:
        """What the export holds, in words ("3 rigid bodies (a, b, c), 12 markers")."""
        def names(ns):
            shown = ", ".join(ns[:6]) + (", ..." if len(ns) > 6 else "")
            return f" ({shown})" if ns else ""
        parts = []
        for one, many, ns in (("rigid body", "rigid bodies", self.rigid_bodies),
                              ("bone", "bones", self.bones),
                              ("rigid-body marker", "rigid-body markers", self.rigid_body_markers),
                              ("marker", "markers", self.markers)):
            if ns:
                parts.append(f"{len(ns)} {one if len(ns) == 1 else many}{names(list(ns))}")
        return ", ".join(parts) if parts else "no rigid bodies, bones or markers"


@dataclass
class PoseBlock:
    """A chunk of consecutive data rows as arrays (n rows, k rigid bodies)."""

    names: tuple[str, ...]
    frame: np.ndarray  # (n,) int64
    t: np.ndarray      # (n,)
    x: np.ndarray      # (n, k) metres, arena frame; NaN where invalid
    y: np.ndarray
    yaw: np.ndarray
    valid: np.ndarray  # (n, k) bool
    markers: dict = field(default_factory=dict)            # name -> (n, 3) or absent
    rigid_body_markers: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.frame)


# ------------------------------------------------------------ header parsing
_LEADING = {"frame": "frame", "time (seconds)": "time", "time": "time", "timecode": "timecode",
            "time code": "timecode"}
_LABELS = {"type", "name", "id", "parent"}
_MARKER_TYPES = {"marker", "rigid body marker", "bone marker", "unlabeled", "unlabeled marker"}
_KIND_WORDS = ("position", "rotation", "marker", "error", "quality")


def _csv_row(line: str) -> list[str]:
    return next(csv.reader([line])) if line.strip() else []


def _num(raw: dict, key: str, kind=float):
    v = raw.get(key)
    if v is None or v == "":
        return None
    try:
        return kind(float(v)) if kind is int else kind(v)
    except ValueError:
        return None


class _Header:
    """Parse rows 1..axis row from an iterator of lines; keeps the line count."""

    def __init__(self, path: str, lines: Iterator[str]):
        self.path = path
        self.lineno = 0
        self._lines = lines

    def _next(self) -> str | None:
        try:
            line = next(self._lines, None)
        except UnicodeDecodeError:
            raise MotiveCsvError("not a Motive CSV export: not UTF-8 text (a binary file?)",
                                 self.path) from None
        if line is not None:
            self.lineno += 1
        return line

    def err(self, msg, line=None, column=None):
        return MotiveCsvError(msg, self.path, line if line is not None else self.lineno, column)

    def parse(self) -> MotiveMetadata:
        first = self._next()
        if first is None:
            raise self.err("empty file: no Motive header", line=1)
        row1 = _csv_row(first.lstrip("\ufeff"))
        if not row1 or row1[0].strip() != "Format Version":
            raise self.err("not a Motive CSV export: row 1 must start with 'Format Version'",
                           line=1, column=1)
        raw = {}
        for i in range(0, len(row1) - 1, 2):
            k = row1[i].strip()
            if k:
                raw[k] = row1[i + 1].strip()
        version = raw.get("Format Version", "")
        if not version:
            raise self.err("row 1 has no 'Format Version' value", line=1, column=2)

        # header rows until the axis row (cell 'Frame' among the first columns)
        rows: list[tuple[int, list[str]]] = []
        axis = None
        while True:
            line = self._next()
            if line is None:
                raise self.err("file ends inside the header: no axis row (Frame,Time,...) found",
                               line=self.lineno + 1, column=1)
            cells = _csv_row(line)
            if not any(c.strip() for c in cells) and not rows:
                continue  # row 2 (empty or only commas)
            if any(c.strip() == "Frame" for c in cells[:3]):
                axis = [c.strip() for c in cells]
                break
            rows.append((self.lineno, cells))
            if len(rows) > 8:
                raise self.err("no axis row (Frame,Time,...) within the header", column=1)
        axis_line = self.lineno

        lead: dict[str, int] = {}
        n_lead = 0
        for j, c in enumerate(axis):
            role = _LEADING.get(c.lower())
            if role is None:
                break
            lead[role] = j
            n_lead = j + 1
        if "frame" not in lead:
            raise self.err("axis row has no 'Frame' column", line=axis_line, column=1)
        if "time" not in lead:
            raise self.err("axis row has no 'Time' column after 'Frame'", line=axis_line,
                           column=lead["frame"] + 2)

        # which header row is which
        labelled: dict[str, tuple[int, list[str]]] = {}
        unlabelled: list[tuple[int, list[str]]] = []
        for ln, cells in rows:
            label = next((c.strip().lower() for c in cells[:n_lead] if c.strip()), None)
            if label in _LABELS:
                labelled[label] = (ln, cells)
            else:
                unlabelled.append((ln, cells))
        kind_row = None
        if unlabelled and any(w in c.lower() for c in unlabelled[-1][1] for w in _KIND_WORDS):
            kind_row = unlabelled.pop()
        if kind_row is None:
            raise self.err("missing header row naming Rotation/Position columns "
                           "(expected just before the axis row)", line=axis_line, column=1)
        if labelled:
            need = ["type", "name", "id"]
            missing = [k for k in need if k not in labelled]
            if missing:
                raise self.err(f"missing header row {missing[0].upper() if missing[0] == 'id' else missing[0].title()!r}",
                               line=axis_line, column=n_lead)
            if unlabelled:
                ln, _ = unlabelled[0]
                raise self.err("unexpected unlabelled header row", line=ln, column=1)
        else:  # 1.21 style: Type, Name, ID[, Parent] by order
            if len(unlabelled) < 3:
                names = ["Type", "Name", "ID"]
                raise self.err(f"missing header row: found {len(unlabelled)} of Type, Name, ID "
                               f"(no {names[len(unlabelled)]!r} row)", line=kind_row[0], column=1)
            if len(unlabelled) > 4:
                raise self.err("too many header rows", line=unlabelled[4][0], column=1)
            for key, r in zip(["type", "name", "id", "parent"], unlabelled):
                labelled[key] = r

        width = max(len(axis), *(len(c) for _, c in rows))

        def cell(key, j):
            r = labelled.get(key)
            if r is None:
                return ""
            cells = r[1]
            return cells[j].strip() if j < len(cells) else ""

        kind_cells = kind_row[1]
        groups: list[ColumnGroup] = []
        cur_key, cur_cols = None, {}
        for j in range(n_lead, width):
            typ = cell("type", j)
            if not typ:
                continue  # padding
            key = (typ, cell("name", j), cell("id", j), cell("parent", j))
            kind = kind_cells[j].strip() if j < len(kind_cells) else ""
            ax = axis[j] if j < len(axis) else ""
            if key != cur_key or (kind, ax) in cur_cols:
                if cur_key is not None:
                    groups.append(ColumnGroup(*cur_key, cur_cols))
                cur_key, cur_cols = key, {}
            cur_cols[(kind, ax)] = j
        if cur_key is not None:
            groups.append(ColumnGroup(*cur_key, cur_cols))

        rot_type = raw.get("Rotation Type") or ""
        units = raw.get("Length Units") or "Meters"
        if units.lower() not in _UNIT_SCALE:
            raise self.err(f"unknown Length Units {units!r}", line=1)
        if rot_type and rot_type != "Quaternion" and sorted(rot_type.upper()) != ["X", "Y", "Z"]:
            raise self.err(f"unknown Rotation Type {rot_type!r}", line=1)

        bodies, bones, rbm, mk = [], [], [], []
        used = set()
        for g in groups:
            t = g.type.lower()
            if t in ("rigid body", "bone"):
                name = g.name if g.name not in used else f"{g.name}#{g.id}"
                used.add(name)
                for ax in "XYZ":
                    if g.col("Position", ax) is None:
                        raise self.err(f"{t} {g.name!r} has no Position {ax} column",
                                       line=axis_line, column=min(g.columns.values()) + 1)
                want = "XYZW" if (rot_type or "Quaternion") == "Quaternion" else "XYZ"
                if not rot_type:
                    want = "XYZW" if g.col("Rotation", "W") is not None else "XYZ"
                for ax in want:
                    if g.col("Rotation", ax) is None:
                        raise self.err(f"{t} {g.name!r} has no Rotation {ax} column",
                                       line=axis_line, column=min(g.columns.values()) + 1)
                (bodies if t == "rigid body" else bones).append((name, g))
            elif t in _MARKER_TYPES and all(g.col("Position", a) is not None for a in "XYZ"):
                (rbm if t == "rigid body marker" else mk).append(g)
        if not rot_type:
            rot_type = "Quaternion" if any(g.col("Rotation", "W") is not None for _, g in bodies + bones) \
                else "XYZ"

        self.lead = lead
        self.bodies = bodies
        self.bones = bones
        self.rbm = rbm
        self.mk = mk
        return MotiveMetadata(
            path=self.path, format_version=version, take_name=raw.get("Take Name"),
            capture_frame_rate=_num(raw, "Capture Frame Rate"),
            export_frame_rate=_num(raw, "Export Frame Rate"),
            capture_start_time=raw.get("Capture Start Time"),
            total_frames_in_take=_num(raw, "Total Frames in Take", int),
            total_exported_frames=_num(raw, "Total Exported Frames", int),
            rotation_type=rot_type, length_units=units,
            coordinate_space=raw.get("Coordinate Space"), raw=raw,
            rigid_bodies=tuple(n for n, _ in bodies),
            rigid_body_markers=tuple(g.name for g in rbm), markers=tuple(g.name for g in mk),
            groups=tuple(groups), has_timecode="timecode" in lead, n_columns=width,
            header_lines=axis_line, bones=tuple(n for n, _ in bones))


def _open_text(path) -> IO[str]:
    # utf-8-sig drops a BOM; newline=None folds CRLF/CR to LF
    return open(path, "r", encoding="utf-8-sig", newline=None)


def read_motive_metadata(path: str | os.PathLike) -> MotiveMetadata:
    """Read only the header of a Motive CSV export."""
    with _open_text(path) as f:
        return _Header(str(path), iter(f)).parse()


# ------------------------------------------------------- data-row plumbing
_EOL = re.compile(rb"\r\n?|\n")  # the line ends of Python's universal newlines


class _LineCursor:
    """A forward-only position in a file: ``line`` lines and ``offset`` bytes consumed.

    Lines end as Python's universal newlines end them (``\n``, ``\r\n`` or ``\r``),
    so line numbers agree with the text-mode header parse.  :meth:`skip_to` scans
    bytes (C speed); :meth:`take` decodes lines for the exact parser."""

    _BLOCK = 1 << 20

    def __init__(self, path: str):
        self._f = open(path, "rb")
        self.line = 0
        self.offset = 0

    def skip_to(self, line: int) -> None:
        f = self._f
        while self.line < line:
            f.seek(self.offset)
            want = self._BLOCK if line - self.line > 64 else self._BLOCK >> 4
            buf = f.read(want)
            if not buf:
                return
            eof = len(buf) < want
            if buf.endswith(b"\r") and not eof:
                nxt = f.read(1)
                if nxt == b"\n":
                    buf += nxt  # keep a CRLF that straddles the read together
            need = line - self.line
            if need <= 64:      # a few lines (the header): stop scanning at the last one needed
                count, last = 0, 0
                for m in _EOL.finditer(buf):
                    count, last = count + 1, m.end()
                    if count == need:
                        self.line += need
                        self.offset += last
                        return
                if count:
                    self.line += count
                    self.offset += last
                    continue
            ends = _EOL.findall(buf)
            if not ends:
                self.offset += len(buf)  # (part of) one long line, or a last line with no EOL
                if eof:
                    self.line += 1
                    return
                continue
            if len(ends) < need:
                self.line += len(ends)
                self.offset += max(buf.rfind(b"\n"), buf.rfind(b"\r")) + 1
                continue
            for i, m in enumerate(_EOL.finditer(buf)):
                if i == need - 1:
                    self.line += need
                    self.offset += m.end()
                    return

    def take(self, n: int) -> list[str]:
        """The next ``n`` lines (fewer at the end), line ends kept."""
        f = self._f
        f.seek(self.offset)
        text = io.TextIOWrapper(f, encoding="utf-8", newline="")
        try:
            lines = list(itertools.islice(text, n))
        finally:
            text.detach()
        self.line += len(lines)
        self.offset += sum(len(s) if s.isascii() else len(s.encode("utf-8")) for s in lines)
        return lines

    def close(self) -> None:
        self._f.close()


class _Prefetch:
    """Run a generator in a worker thread, a few items ahead of the consumer.

    pyarrow parses with the GIL released, so the next Arrow block is parsed while
    this thread turns the previous one into poses.  Exceptions are re-raised in
    the consumer; :meth:`close` stops and joins the worker."""

    _END = object()

    def __init__(self, gen, depth: int = 2):
        self._gen = gen
        self._q: queue.Queue = queue.Queue(depth)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="motive-csv-arrow", daemon=True)
        self._thread.start()

    def _put(self, item) -> bool:
        while not self._stop.is_set():
            try:
                self._q.put(item, timeout=0.05)
                return True
            except queue.Full:
                pass
        return False

    def _run(self):
        try:
            for item in self._gen:
                if not self._put((True, item)):
                    break
        except BaseException as e:  # noqa: BLE001 - handed to the consumer
            self._put((False, e))
        finally:
            self._gen.close()
            self._put((True, self._END))

    def __iter__(self):
        return self

    def __next__(self):
        if self._thread is None:
            raise StopIteration
        ok, item = self._q.get()
        if not ok:
            self.close()
            raise item
        if item is self._END:
            self.close()
            raise StopIteration
        return item

    def close(self) -> None:
        if self._thread is None:
            return
        self._stop.set()
        while self._thread.is_alive():
            try:
                self._q.get(timeout=0.05)
            except queue.Empty:
                pass
        self._thread.join()
        self._thread = None


_ARROW = None


def _arrow():
    """pyarrow and pyarrow.csv, imported on first use (the fast data-row path)."""
    global _ARROW
    if _ARROW is None:
        import pyarrow
        import pyarrow.csv
        _ARROW = (pyarrow, pyarrow.csv)
    return _ARROW


# ------------------------------------------------------------ the reader
class MotiveCsvSource(PoseSource):
    """Stream a Motive CSV export as :class:`Frame` objects (or :class:`PoseBlock` arrays).

    ``clock``: None replays as fast as possible; a :class:`~hil.sources.base.Clock`
    paces frames so that frame k is yielded at clock time start + (t_k - t_0) / speed
    (the clock decides how time passes; nothing here reads the wall clock).
    ``chunk_lines``: rows parsed per vectorised chunk.
    """

    def __init__(self, path: str | os.PathLike, transform: FloorTransform | None = None, *,
                 include_points: bool = False, clock: Clock | None = None, speed: float = 1.0,
                 chunk_lines: int = 4096, include_bones: bool = False):
        self.path = str(path)
        self.include_bones = include_bones
        self.transform = transform or FloorTransform()
        self.include_points = include_points
        self.clock = clock
        if speed <= 0:
            raise ValueError(f"speed must be positive, got {speed}")
        self.speed = float(speed)
        self.chunk_lines = max(1, int(chunk_lines))
        self._file = _open_text(self.path)
        try:
            self._hdr = _Header(self.path, iter(self._file))
            self.metadata = self._hdr.parse()
        except BaseException:
            self._file.close()
            raise
        self._started = False
        self._cursor: _LineCursor | None = None
        self._setup_columns()

    # column bookkeeping
    def _setup_columns(self):
        h, md = self._hdr, self.metadata
        self._unit = _UNIT_SCALE[md.length_units.lower()]
        self._quat = md.rotation_type == "Quaternion"
        cols = [h.lead["frame"], h.lead["time"]]
        self._body_cols = []
        bodies = h.bodies + (h.bones if self.include_bones else [])
        self._names = tuple(n for n, _ in bodies)
        self.body_names = self._names   # the bodies of every frame / block, in column order
        for _, g in bodies:
            rot = [g.col("Rotation", a) for a in ("XYZW" if self._quat else "XYZ")]
            pos = [g.col("Position", a) for a in "XYZ"]
            self._body_cols.append((rot, pos))
            cols += rot + pos
        self._point_groups = []
        if self.include_points:
            for g in h.rbm + h.mk:
                self._point_groups.append(g)
                cols += [g.col("Position", a) for a in "XYZ"]
        # unique, sorted list of columns to read, and where each lands
        self._use = sorted(set(cols))
        self._pos = {c: i for i, c in enumerate(self._use)}
        self._need = max(self._use) + 1
        self._numeric_only = not self.metadata.has_timecode
        # Arrow block: about one chunk of rows (bytes per row guessed from the width)
        self.arrow_block_size = int(min(max(self.chunk_lines * self.metadata.n_columns * 10, 1 << 16),
                                        1 << 22))

    # parsing
    def _parse_slow(self, lines: Sequence[str], first_line: int):
        rows, keep_lines = [], []
        use, path = self._use, self.path
        need = self._need
        for k, line in enumerate(lines):
            ln = first_line + k
            s = line.rstrip("\r\n")
            if not s.strip(" ,"):
                continue  # blank line (e.g. a trailing one)
            cells = next(csv.reader([s])) if '"' in s else s.split(",")
            if len(cells) < need:
                raise MotiveCsvError(
                    f"truncated row: {len(cells)} columns, expected at least {need}",
                    path, ln, len(cells) + 1)
            vals = []
            for c in use:
                v = cells[c].strip()
                if not v:
                    vals.append(math.nan)
                    continue
                try:
                    vals.append(float(v))
                except ValueError:
                    raise MotiveCsvError(f"cannot read {v!r} as a number", path, ln, c + 1) \
                        from None
            rows.append(vals)
            keep_lines.append(ln)
        arr = np.array(rows, dtype=float).reshape(len(rows), len(use))
        self._check_leading(arr, keep_lines)
        return arr

    def _check_leading(self, arr, line_numbers):
        f = arr[:, self._pos[self._hdr.lead["frame"]]]
        t = arr[:, self._pos[self._hdr.lead["time"]]]
        bad = ~np.isfinite(f) | ~np.isfinite(t)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            col = self._hdr.lead["frame"] if not np.isfinite(f[i]) else self._hdr.lead["time"]
            raise MotiveCsvError("blank frame number or time", self.path,
                                 line_numbers[i] if line_numbers else None, col + 1)

    def _block(self, arr: np.ndarray) -> PoseBlock:
        p, u, tf = self._pos, self._unit, self.transform
        frame = arr[:, p[self._hdr.lead["frame"]]].astype(np.int64)
        t = arr[:, p[self._hdr.lead["time"]]].copy()
        n, k = len(arr), len(self._body_cols)
        xs, ys, yaws = np.empty((n, k)), np.empty((n, k)), np.empty((n, k))
        valid = np.empty((n, k), bool)
        order = self.metadata.rotation_type
        for b, (rot, pos) in enumerate(self._body_cols):
            r = [arr[:, p[c]] for c in rot]
            X, Y, Z = (arr[:, p[c]] * u for c in pos)
            if self._quat:
                yaw_up = yaw_from_quaternion(*r, up_axis=tf.up_axis)
            else:
                yaw_up = yaw_from_euler(*r, order=order.upper(), up_axis=tf.up_axis)
            ok = np.isfinite(X) & np.isfinite(Y) & np.isfinite(Z)
            for c in r:
                ok &= np.isfinite(c)
            x, y, yaw, _ = tf.to_floor(X, Y, Z, yaw_up)
            yaw = np.pi - np.mod(np.pi - yaw, 2 * np.pi)
            x[~ok] = y[~ok] = yaw[~ok] = np.nan
            xs[:, b], ys[:, b], yaws[:, b], valid[:, b] = x, y, yaw, ok
        blk = PoseBlock(self._names, frame, t, xs, ys, yaws, valid)
        for g in self._point_groups:
            X, Y, Z = (arr[:, p[g.col("Position", a)]] * u for a in "XYZ")
            x, y, _, h = tf.to_floor(X, Y, Z, 0.0)
            pts = np.stack([x, y, h], axis=1)
            (blk.rigid_body_markers if g.type.lower() == "rigid body marker"
             else blk.markers)[g.name] = pts
        return blk

    def iter_blocks(self) -> Iterator[PoseBlock]:
        """Stream the data rows as :class:`PoseBlock` chunks (the fast interface).

        Chunk k holds the data rows among data lines k*chunk_lines ..
        (k+1)*chunk_lines - 1 (blank lines give no row), whichever path parsed it."""
        if self._closed:
            raise ValueError("MotiveCsvSource is closed")
        if self._started:
            raise RuntimeError("a MotiveCsvSource can be iterated once; open a new one to replay")
        self._started = True
        arrays = self._arrays_fast() if self._numeric_only else self._arrays_exact()
        try:
            for arr in arrays:
                if len(arr):
                    yield self._block(arr)
        except UnicodeDecodeError:
            raise MotiveCsvError("the data rows are not UTF-8 text (a binary file?)",
                                 self.path) from None

    def _arrays_exact(self) -> Iterator[np.ndarray]:
        """Chunks parsed line by line from the header's text stream."""
        f = self._file
        line_no = self._hdr.lineno + 1
        while True:
            lines = list(itertools.islice(f, self.chunk_lines))
            if not lines:
                return
            yield self._parse_slow(lines, line_no)
            line_no += len(lines)

    def _arrays_fast(self) -> Iterator[np.ndarray]:
        """Chunks parsed by pyarrow's streaming CSV reader, the exact parser as fallback.

        Quoting is off and empty lines are kept (as all-null rows), so Arrow row i
        of a run is line i of that run: chunks are cut on the same line boundaries
        as the exact path.  A chunk with a blank/non-finite frame or time (blank
        line, only commas, a real error) is re-parsed exactly; on an Arrow error
        (a cell it cannot convert, a row with a different column count, quotes...)
        the chunk where it stopped is parsed exactly and a new Arrow run starts at
        the next chunk.  So every error is the exact parser's: file, line, column.
        """
        pa, pacsv = _arrow()
        C, use = self.chunk_lines, self._use
        first_line = self._hdr.lineno + 1  # file line number of data line 0
        if self._cursor is None:
            self._cursor = _LineCursor(self.path)
        cur = self._cursor
        cur.skip_to(self._hdr.lineno)
        base = cur.line
        size = os.path.getsize(self.path)
        f_col, t_col = self._pos[self._hdr.lead["frame"]], self._pos[self._hdr.lead["time"]]
        names = [f"f{c}" for c in use]
        parse_opts = pacsv.ParseOptions(delimiter=",", quote_char=False, escape_char=False,
                                        newlines_in_values=False, ignore_empty_lines=False)
        convert_opts = pacsv.ConvertOptions(
            column_types={n: pa.float64() for n in names}, include_columns=names,
            null_values=[""], strings_can_be_null=False, quoted_strings_can_be_null=False)
        block_size = self.arrow_block_size

        def exact(k):
            cur.skip_to(base + k * C)
            return self._parse_slow(cur.take(C), first_line + k * C)

        def good(a):
            return bool(np.isfinite(a[f_col]).all() and np.isfinite(a[t_col]).all())

        k = 0  # next chunk to yield
        while True:
            cur.skip_to(base + k * C)
            if cur.line < base + k * C or cur.offset >= size:
                return
            src = pa.OSFile(self.path)
            batches = None
            try:
                src.seek(cur.offset)
                pending: list[np.ndarray] = []  # (n_use, rows) arrays, < C rows in all
                n_pending = 0
                failed = False
                big = size - cur.offset > 2 * block_size
                batches = self._arrow_batches(src, pacsv, block_size, parse_opts, convert_opts, big)
                if big:
                    # parse the next block in a worker thread while this one becomes poses;
                    # a short file is parsed inline (a thread costs more than it saves)
                    batches = _Prefetch(batches)
                for a in batches:
                    if a is None:
                        failed = True
                        break
                    pending.append(a)
                    n_pending += a.shape[1]
                    while n_pending >= C:
                        cat = pending[0] if len(pending) == 1 else np.concatenate(pending, axis=1)
                        chunk, rest = cat[:, :C], cat[:, C:]
                        pending, n_pending = ([rest], rest.shape[1]) if rest.shape[1] else ([], 0)
                        yield chunk.T if good(chunk) else exact(k)
                        k += 1
                if not failed:
                    if n_pending:
                        cat = pending[0] if len(pending) == 1 else np.concatenate(pending, axis=1)
                        yield cat.T if good(cat) else exact(k)
                    return
            finally:
                if batches is not None:
                    batches.close()
                src.close()
            yield exact(k)  # where Arrow stopped; then a new Arrow run from the next chunk
            k += 1

    @staticmethod
    def _arrow_batches(src, pacsv, block_size, parse_opts, convert_opts, threads=True):
        """(n_use, rows) float arrays from an Arrow CSV run; None (then stop) on an Arrow error.
        ``threads``: Arrow's thread pool (a short file is faster without)."""
        pa, _ = _arrow()
        reader = None
        try:
            reader = pacsv.open_csv(
                src, read_options=pacsv.ReadOptions(use_threads=threads, block_size=block_size,
                                                    autogenerate_column_names=True),
                parse_options=parse_opts, convert_options=convert_opts)
            for batch in reader:
                a = np.empty((batch.num_columns, batch.num_rows))
                for j, col in enumerate(batch.columns):
                    a[j] = col.to_numpy(zero_copy_only=False)
                yield a
        except pa.ArrowException:
            yield None
        finally:
            if reader is not None:
                reader.close()

    def _frames(self) -> Iterator[Frame]:
        names = self._names
        clock, speed = self.clock, self.speed
        points = self.include_points
        pose, plain_frame = _new_pose, _new_frame
        c0 = t0 = None
        for blk in self.iter_blocks():
            # per body: a column of BodyPose objects; then one dict per row
            cols = [list(map(pose, blk.x[:, j].tolist(), blk.y[:, j].tolist(),
                             blk.yaw[:, j].tolist(), blk.valid[:, j].tolist()))
                    for j in range(len(names))]
            ts, fr = blk.t.tolist(), blk.frame.tolist()
            rows = zip(*cols) if cols else itertools.repeat((), len(ts))
            if points:
                mk = {n: a.tolist() for n, a in blk.markers.items()}
                rb = {n: a.tolist() for n, a in blk.rigid_body_markers.items()}
            for i, poses in enumerate(rows):
                bodies = dict(zip(names, poses))
                if points:
                    frame = MotiveFrame(ts[i], bodies, fr[i],
                                        markers={n: _pt(a[i]) for n, a in mk.items()},
                                        rigid_body_markers={n: _pt(a[i]) for n, a in rb.items()})
                else:
                    frame = plain_frame(ts[i], bodies, fr[i])
                if clock is not None:
                    if c0 is None:
                        c0, t0 = clock.now(), ts[i]
                    wait = c0 + (ts[i] - t0) / speed - clock.now()
                    if wait > 0:
                        clock.sleep(wait)
                yield frame

    def _close(self) -> None:
        self._file.close()
        if self._cursor is not None:
            self._cursor.close()


def _is_plain(cls, sample: tuple) -> bool:
    """True when ``cls(*sample)`` is nothing but its fields in ``__dict__`` (a dataclass
    with no ``__post_init__``, no slots): then filling ``__dict__`` builds the same object."""
    import dataclasses
    if not dataclasses.is_dataclass(cls) or hasattr(cls, "__post_init__") or \
            any("__slots__" in vars(k) for k in cls.__mro__[:-1]):
        return False
    names = tuple(f.name for f in dataclasses.fields(cls))
    try:
        return len(names) == len(sample) and vars(cls(*sample)) == dict(zip(names, sample))
    except TypeError:
        return False


def _pose_factory():
    if not _is_plain(BodyPose, (1.0, 2.0, 3.0, False)):
        return BodyPose

    def pose(x, y, yaw, valid, _new=object.__new__, _cls=BodyPose):
        # BodyPose(x, y, yaw, valid) without the frozen-dataclass __init__ overhead
        o = _new(_cls)
        d = o.__dict__
        d["x"] = x
        d["y"] = y
        d["yaw"] = yaw
        d["valid"] = valid
        return o
    return pose


def _frame_factory():
    if not _is_plain(Frame, (1.0, {}, 2)):
        return Frame

    def frame(t, bodies, index, _new=object.__new__, _cls=Frame):
        o = _new(_cls)
        d = o.__dict__
        d["t"] = t
        d["bodies"] = bodies
        d["index"] = index
        return o
    return frame


_new_pose = _pose_factory()
_new_frame = _frame_factory()


def _pt(p):
    return None if any(v != v for v in p) else (p[0], p[1], p[2])


# ------------------------------------------------------------ the writer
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


def is_stack_recording(md: "MotiveMetadata") -> bool:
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
