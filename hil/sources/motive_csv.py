"""OptiTrack Motive CSV exports: streaming reader (a :class:`PoseSource`) and writer.

Reading
-------
:class:`MotiveCsvSource` reads Motive CSV format versions 1.21 to 1.25.  Columns
are found from the header rows (Type, Name, ID, optional Parent, the
Rotation/Position row and the axis row), never by position: 1.21's unlabelled
header rows, 1.23's ``,Type`` / ``,Name`` / ``,ID`` labels, an extra ``Parent``
row and a leading ``TimeCode`` column are all accepted; header labels, kinds
(``Rotation``/``Position``) and axis letters (``X``, ``w``...) in any case.  An
export with no asset columns is refused: "this file holds no rigid bodies or
markers".  The header's per-column work is done in arrays
(:mod:`hil.sources.motive_layout`: its rows split and compared by compiled helpers
when numba is loaded, in Python otherwise, with the same result), and
``MotiveMetadata.groups`` is built on first use.  The data rows are streamed in chunks of ``chunk_lines`` lines from the
file's bytes, read once with the header when the file is at most 1 MB (a short
take: opening it is most of its cost), else from a memory map of the file (a
large take is never read into memory whole); chunks
are parsed by a compiled scanner of plain decimal cells
(:mod:`hil.sources.motive_rows`, exact: the same floats as ``float()``; used
once numba is loaded, or for 8 MB of data rows or more, which pay for
numba's start-up; without numba, or for a short file in a process that has not
loaded it, every chunk goes to the exact parser), falling back, chunk by
chunk, to an exact line-by-line parse for anything else
(blank or comma-only lines, quoted cells, spaces, short rows, errors), so that
errors report the line and column of what cannot be read
(:class:`MotiveCsvError`).  Both paths give identical frames.

* Rigid bodies become ``Frame.bodies[name] = BodyPose(x, y, yaw, valid)``.
  A rigid body with any blank pose cell (Motive writes lost tracking as blank
  cells) is ``valid=False`` with NaN coordinates.
* Rotations: quaternion (X, Y, Z, W; W = -1 identity is the same rotation) or
  Euler angles in degrees (``Rotation Type`` ``XYZ``, ``ZYX``, ...; the order
  string names intrinsic rotations, R = R_a R_b R_c for order ``abc``).
* ``Length Units`` Meters, Centimeters or Millimeters; output is metres.
* Markers (``Marker``, ``Rigid Body Marker``, ``Bone Marker``, ``Unlabeled``)
  are optional point data: with ``include_points=True`` frames are
  :class:`MotiveFrame` (a ``Frame`` subclass) with ``markers`` (``Marker`` and
  ``Unlabeled``), ``rigid_body_markers`` and ``bone_markers`` dicts of name ->
  (x, y, height) in floor metres, or None when blank (a skeleton export names
  each marker twice, as a ``Bone Marker`` and as a labelled ``Marker``: one in
  each dict).
* Skeleton bones (``Bone``) read like rigid bodies with ``include_bones=True``.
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
import mmap
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Iterable, Iterator, Sequence
import numpy as np

from hil.model import BodyPose, Frame
from hil.plain_values import plain_maker
from hil.sources.base import Clock, PoseSource
from hil.sources.motive_floor import _UNIT_SCALE, FloorTransform, yaw_from_euler, yaw_from_quaternion
from hil.sources.motive_header import (
    ColumnGroup, MotiveCsvError, MotiveMetadata, _compiled_rows, read_header, read_motive_metadata,
)
from hil.sources.motive_writer import (STACK_RECORDING_KEY, STACK_RECORDING_VALUE, MotiveCsvWriter,  # noqa: F401
                                      is_stack_recording, write_motive_csv)

__all__ = [
    "MotiveCsvError", "FloorTransform", "MotiveFrame", "ColumnGroup", "MotiveMetadata",
    "PoseBlock", "MotiveCsvSource", "read_motive_metadata", "MotiveCsvWriter",
    "write_motive_csv", "yaw_from_quaternion", "yaw_from_euler",
]


# ------------------------------------------------------------ data classes
@dataclass(frozen=True)
class MotiveFrame(Frame):
    """A Frame with optional marker points: name -> (x, y, height) floor metres, or None."""

    markers: dict = field(default_factory=dict)
    rigid_body_markers: dict = field(default_factory=dict)
    bone_markers: dict = field(default_factory=dict)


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
    bone_markers: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.frame)


# ------------------------------------------------------- data-row plumbing
class _LineCursor:
    """A forward-only position in a binary file object: ``line`` lines and ``offset`` bytes consumed.

    Lines end as Python's universal newlines end them (``\n``, ``\r\n`` or ``\r``),
    as the header reader and the scanner count them.  :meth:`take` decodes lines
    for the exact parser."""

    def __init__(self, f):
        self._f = f
        self.line = 0
        self.offset = 0

    def seek(self, line: int, offset: int) -> None:
        """Stand at byte ``offset``, the start of line ``line`` + 1 (found by the caller)."""
        self.line, self.offset = line, offset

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


# ------------------------------------------------------------ the reader
_DEFAULT_TRANSFORM = FloorTransform()   # frozen: one for every source without its own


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
        self.transform = transform or _DEFAULT_TRANSFORM
        self.include_points = include_points
        self.clock = clock
        if speed <= 0:
            raise ValueError(f"speed must be positive, got {speed}")
        self.speed = float(speed)
        self.chunk_lines = max(1, int(chunk_lines))
        self._hdr, self.metadata, self._data_offset, self._data = read_header(self.path)
        self._started = False
        self._cursor: _LineCursor | None = None
        self._setup_columns()

    # column bookkeeping
    def _setup_columns(self):
        h, md = self._hdr, self.metadata
        self._unit = _UNIT_SCALE[md.length_units.lower()]
        self._quat = md.rotation_type == "Quaternion"
        kinds = ("rigid body", "bone") if self.include_bones else ("rigid body",)
        self._names = tuple(name for k in kinds for name in h.poses[k][0])
        self.body_names = self._names   # the bodies of every frame / block, in column order
        n_rot = 4 if self._quat else 3
        rot = np.concatenate([h.poses[k][2][:, :n_rot] for k in kinds])
        pos = np.concatenate([h.poses[k][1] for k in kinds])
        # point groups by the PoseBlock / MotiveFrame dict they fill, in column order
        self._point_groups = [(attr, names) for attr, names, _ in h.points] if self.include_points else []
        pts = np.concatenate([c for _, _, c in h.points]) if self.include_points else np.empty((0, 3), np.int64)
        # unique, sorted columns to read, and where each lands
        cols = np.concatenate([[h.lead["frame"], h.lead["time"]], rot.ravel(), pos.ravel(),
                               pts.ravel()]).astype(np.int64)
        read = np.zeros(int(cols.max()) + 1, bool)
        read[cols] = True
        use = np.flatnonzero(read)
        where = (np.cumsum(read) - 1)[cols]
        self._use, self._use_ix = use.tolist(), use
        self._need = self._use[-1] + 1
        a, b = 2 + rot.size, 2 + rot.size + pos.size
        self._rot_ix, self._pos_ix = where[2:a].reshape(rot.shape), where[a:b].reshape(pos.shape)
        self._pt_ix = where[b:].reshape(pts.shape)
        self._f_ix, self._t_ix = int(where[0]), int(where[1])
        self._numeric_only = True   # False: every chunk by the exact parser (tests compare the two)
        self._compiled_block = True   # False: the block's terms by numpy (tests compare the two)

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
        f = arr[:, self._f_ix]
        t = arr[:, self._t_ix]
        bad = ~np.isfinite(f) | ~np.isfinite(t)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            col = self._hdr.lead["frame"] if not np.isfinite(f[i]) else self._hdr.lead["time"]
            raise MotiveCsvError("blank frame number or time", self.path,
                                 line_numbers[i] if line_numbers else None, col + 1)

    def _block(self, arr: np.ndarray) -> PoseBlock:
        """Rows (n, len(_use)) -> poses of every body and points of every marker at once
        (the element-wise terms of quaternion poses compiled when
        :mod:`hil.sources.motive_rows` is loaded: the same operations in the same order,
        the same values; a lost body's are NaN either way)."""
        u, tf = self._unit, self.transform
        frame = arr[:, self._f_ix].astype(np.int64)
        t = arr[:, self._t_ix].copy()
        rows = sys.modules.get("hil.sources.motive_rows") if self._compiled_block else None
        fl = (tf.up_axis == "Y", math.cos(tf.rotation_rad), math.sin(tf.rotation_rad), float(tf.scale),
              float(tf.offset_x_m), float(tf.offset_y_m))
        if rows is not None and self._quat:
            num, den, x, y, valid = rows.pose_terms(arr, self._rot_ix, self._pos_ix, u, *fl)
            yaw = np.arctan2(num, den) + tf.rotation_rad
        else:
            x, y, yaw, valid = self._poses_numpy(arr)
        yaw = np.pi - np.mod(np.pi - yaw, 2 * np.pi)
        if not valid.all():
            lost = ~valid
            x[lost] = y[lost] = yaw[lost] = np.nan
        blk = PoseBlock(self._names, frame, t, x, y, yaw, valid)
        if self._point_groups:
            Q = arr[:, self._pt_ix] * u   # (n, m, 3)
            qx, qy, _, qh = tf.to_floor(Q[..., 0], Q[..., 1], Q[..., 2], 0.0)
            pts = list(np.stack([qx, qy, qh], axis=2).transpose(1, 0, 2))   # pts[i]: marker i, (n, 3)
            i = 0
            for attr, names in self._point_groups:
                getattr(blk, attr).update(zip(names, pts[i:i + len(names)]))
                i += len(names)
        return blk

    def _poses_numpy(self, arr: np.ndarray):
        """(x, y, yaw, valid) of every body, by numpy (yaw before wrapping to (-pi, pi])."""
        u, tf = self._unit, self.transform
        R = arr[:, self._rot_ix]          # (n, k, 4 or 3)
        P = arr[:, self._pos_ix] * u      # (n, k, 3) metres
        if self._quat:
            yaw_up = yaw_from_quaternion(R[..., 0], R[..., 1], R[..., 2], R[..., 3], up_axis=tf.up_axis)
        else:
            yaw_up = yaw_from_euler(R[..., 0], R[..., 1], R[..., 2],
                                    order=self.metadata.rotation_type.upper(), up_axis=tf.up_axis)
        valid = np.isfinite(P).all(axis=2) & np.isfinite(R).all(axis=2)
        x, y, yaw, _ = tf.to_floor(P[..., 0], P[..., 1], P[..., 2], yaw_up)
        return x, y, yaw, valid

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

    def _cursor_at_data(self) -> _LineCursor:
        if self._cursor is None:
            f = io.BytesIO(self._data) if self._data is not None else open(self.path, "rb")
            self._cursor = _LineCursor(f)
            self._cursor.seek(self._hdr.lineno, self._data_offset)
        return self._cursor

    def _arrays_exact(self) -> Iterator[np.ndarray]:
        """Chunks parsed line by line."""
        cur = self._cursor_at_data()
        while True:
            first = cur.line + 1
            lines = cur.take(self.chunk_lines)
            if not lines:
                return
            yield self._parse_slow(lines, first)

    def _arrays_fast(self) -> Iterator[np.ndarray]:
        """Chunks parsed by the compiled scanner (:mod:`hil.sources.motive_rows`) from the
        file's bytes (read whole when small) or a memory map of it, the exact parser
        as fallback.

        The scanner reads chunk k (data lines k*C .. (k+1)*C - 1) when every line of
        it holds only plain decimals or empty cells and a frame number and a time;
        otherwise (a blank line, quotes, spaces, a short row, a real error...) the
        exact parser reads that same chunk, and the scanner goes on from the next.
        So every error is the exact parser's: file, line, column."""
        C = self.chunk_lines
        line, pos = self._hdr.lineno, self._data_offset
        mm = None
        if self._data is not None:
            size = len(self._data)
        else:
            with open(self.path, "rb") as f:
                size = os.fstat(f.fileno()).st_size
                if size > pos:
                    mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        if size <= pos:
            return
        scan_rows = _scanner(size - pos)
        if scan_rows is None:
            if mm is not None:
                mm.close()
            yield from self._arrays_exact()
            return
        buf = None
        try:
            buf = np.frombuffer(self._data if mm is None else mm, np.uint8)
            slots = np.full(self._need, -1, np.int64)
            slots[self._use_ix] = np.arange(len(self._use_ix))
            # a row has at least one byte per cell: no chunk needs more rows than this
            out = np.empty((min(C, (size - pos) // self._need + 1), len(self._use_ix)))
            fc, tc = self._f_ix, self._t_ix
            # a third of the cells or more after the last one read: find the line ends first
            wide = (self.metadata.n_columns - self._need) * 3 >= self.metadata.n_columns
            while pos < size:
                rows, end, ok = scan_rows(buf, pos, C, slots, out, wide)
                a = out[:rows]
                if ok and np.isfinite(a[:, fc]).all() and np.isfinite(a[:, tc]).all():
                    yield a
                    line, pos = line + rows, end
                    continue
                cur = self._cursor_at_data()
                cur.seek(line, pos)
                yield self._parse_slow(cur.take(C), line + 1)
                line, pos = cur.line, cur.offset
        finally:
            del buf   # the map cannot close while an array looks into it
            if mm is not None:
                mm.close()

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
                bm = {n: a.tolist() for n, a in blk.bone_markers.items()}
            for i, poses in enumerate(rows):
                bodies = dict(zip(names, poses))
                if points:
                    frame = MotiveFrame(ts[i], bodies, fr[i],
                                        markers={n: _pt(a[i]) for n, a in mk.items()},
                                        rigid_body_markers={n: _pt(a[i]) for n, a in rb.items()},
                                        bone_markers={n: _pt(a[i]) for n, a in bm.items()})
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
        if self._cursor is not None:
            self._cursor.close()


def _scanner(data_bytes: int):
    """The compiled row scanner when it pays (:func:`~hil.sources.motive_header._compiled_rows`:
    numba already loaded, as in a process that runs the controller, or at least
    ``COMPILED_MIN_BYTES`` of data rows, where numba's start-up of about 1.5 s costs less
    than the exact parser's time).  None otherwise, and where numba does not import: the
    exact parser reads every chunk (the same frames, slower)."""
    rows = _compiled_rows(data_bytes)
    return rows.scan_rows if rows is not None else None


_new_pose = plain_maker(BodyPose)      # BodyPose(x, y, yaw, valid), cheaply
_new_frame = plain_maker(Frame)        # Frame(t, bodies, index)


def _pt(p):
    return None if any(v != v for v in p) else (p[0], p[1], p[2])
