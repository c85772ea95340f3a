"""Motive CSV header rows -> :class:`MotiveMetadata` (what the export holds, and where).

Part of the Motive CSV reader (:mod:`hil.sources.motive_csv`, whose docstring
describes the format versions and header layouts accepted).
"""
from __future__ import annotations

import codecs
import io
import os
import sys
from dataclasses import dataclass
from typing import Iterator

import numpy as np

from hil.sources.motive_floor import _UNIT_SCALE
from hil.sources.motive_layout import (  # noqa: F401  (ColumnGroup: re-exported)
    _BLANK, BONE, BONE_MARKER, MARKER, RIGID_BODY, RIGID_BODY_MARKER, ColumnGroup, Layout, _csv_row, make_row,
)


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


class _LazyGroups:
    """``MotiveMetadata.groups``: a tuple of :class:`ColumnGroup`, given either as one
    or as the header's :class:`~hil.sources.motive_layout.Layout`, whose groups are
    then built on first use (a 767-column export has about 190: building them costs
    more than the rest of the header).  A dataclass field whose class access raises
    AttributeError has no default; repr, == and ``replace`` see the tuple."""

    def __set_name__(self, owner, name):
        self._key = "_" + name

    def __get__(self, obj, owner=None):
        if obj is None:
            raise AttributeError(self._key[1:])
        v = obj.__dict__[self._key]
        if not isinstance(v, tuple):
            v = obj.__dict__[self._key] = v.column_groups()
        return v

    def __set__(self, obj, value):
        obj.__dict__[self._key] = value if hasattr(value, "column_groups") else tuple(value)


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
    groups: tuple[ColumnGroup, ...] = _LazyGroups()  # type: ignore[assignment]
    has_timecode: bool
    n_columns: int
    header_lines: int  # number of lines before the first data row
    bones: tuple[str, ...] = ()   # skeleton bones (Type "Bone"): poses like rigid bodies
    bone_markers: tuple[str, ...] = ()  # where a skeleton puts its markers (Type "Bone Marker")

    def __getstate__(self):
        """For pickle and copy (a replay plan goes to a child process): the groups built."""
        state = dict(self.__dict__)
        state["_groups"] = self.groups
        return state

    def describe(self) -> str:
        """What the export holds, in words ("3 rigid bodies (a, b, c), 12 markers")."""
        def names(ns):
            shown = ", ".join(ns[:6]) + (", ..." if len(ns) > 6 else "")
            return f" ({shown})" if ns else ""
        parts = []
        for one, many, ns in (("rigid body", "rigid bodies", self.rigid_bodies),
                              ("bone", "bones", self.bones),
                              ("rigid-body marker", "rigid-body markers", self.rigid_body_markers),
                              ("bone marker", "bone markers", self.bone_markers),
                              ("marker", "markers", self.markers)):
            if ns:
                parts.append(f"{len(ns)} {one if len(ns) == 1 else many}{names(list(ns))}")
        return ", ".join(parts) if parts else "no rigid bodies, bones or markers"


# ------------------------------------------------------------ header parsing
_LEADING = {"frame": "frame", "time (seconds)": "time", "time": "time", "timecode": "timecode",
            "time code": "timecode"}
_LABELS = {"type", "name", "id", "parent"}
_KIND_WORDS = ("position", "rotation", "marker", "error", "quality")


class _ByteLines:
    """The lines of a binary file as UTF-8 text, line ends (universal newlines)
    dropped; ``offset``: the bytes consumed by the lines returned so far (so the
    data rows start at ``offset`` once the header is read)."""

    _READ = 1 << 16

    def __init__(self, f):
        self._f = f
        self._buf = b""
        self._at = 0
        self._eof = False
        self._check = codecs.getincrementaldecoder("utf-8")()
        self.offset = 0

    def __iter__(self):
        return self

    def __next__(self) -> str:
        while True:
            buf, at = self._buf, self._at
            nl = buf.find(b"\n", at)
            cr = buf.find(b"\r", at, nl if nl >= 0 else len(buf))
            end = cr if cr >= 0 else nl
            # a CR at the end of what was read may be the first half of a CRLF
            if end >= 0 and (end + 1 < len(buf) or self._eof or cr < 0):
                after = end + 2 if cr >= 0 and buf[end + 1:end + 2] == b"\n" else end + 1
                self._at = after
                self.offset += after - at
                return buf[at:end].decode("utf-8")
            if self._eof:
                if at >= len(buf):
                    raise StopIteration
                self._at = len(buf)
                self.offset += len(buf) - at
                return buf[at:].decode("utf-8")
            more = self._f.read(self._READ)
            # not UTF-8: fail here, as a text file would (ASCII after whole characters is)
            if not (more.isascii() and not self._check.getstate()[0]):
                self._check.decode(more, final=not more)
            self._eof = not more
            self._buf, self._at = buf[at:] + more, 0


def _num(raw: dict, key: str, kind=float):
    v = raw.get(key)
    if v is None or v == "":
        return None
    try:
        return kind(float(v)) if kind is int else kind(v)
    except ValueError:
        return None



class _Header:
    """Parse rows 1..axis row from an iterator of lines; keeps the line count.

    ``rows``: :mod:`hil.sources.motive_rows` to split the wide rows compiled, or None
    (Python)."""

    def __init__(self, path: str, lines: Iterator[str], rows=None):
        self.path = path
        self.lineno = 0
        self._lines = lines
        self._rows = rows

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
        raw, version = self._row1()
        rows, axis = self._header_rows()
        axis_line = self.lineno
        lead, n_lead = self._lead(axis, axis_line)
        width = max([axis.n] + [r.n for _, r in rows])
        if not axis.any_text(n_lead) and not any(r.any_text(n_lead) for _, r in rows):
            raise self.err("this file holds no rigid bodies or markers (no asset columns after "
                           "Frame and Time): export them from Motive", line=axis_line,
                           column=n_lead + 1)
        labelled, kind_row = self._which_rows(rows, n_lead, axis_line)
        layout = Layout(labelled, kind_row[1], axis, n_lead, width, self._rows)
        rot_type = raw.get("Rotation Type") or ""
        units = raw.get("Length Units") or "Meters"
        if units.lower() not in _UNIT_SCALE:
            raise self.err(f"unknown Length Units {units!r}", line=1)
        if rot_type and rot_type != "Quaternion" and sorted(rot_type.upper()) != ["X", "Y", "Z"]:
            raise self.err(f"unknown Rotation Type {rot_type!r}", line=1)
        self.poses = self._poses(layout, rot_type, axis_line)
        self.points = self._points(layout)
        if not rot_type:
            rot_type = "Quaternion" if any((r[:, 3] >= 0).any() for _, _, r in self.poses.values()) \
                else "XYZ"
        self.lead = lead
        return MotiveMetadata(
            path=self.path, format_version=version, take_name=raw.get("Take Name"),
            capture_frame_rate=_num(raw, "Capture Frame Rate"),
            export_frame_rate=_num(raw, "Export Frame Rate"),
            capture_start_time=raw.get("Capture Start Time"),
            total_frames_in_take=_num(raw, "Total Frames in Take", int),
            total_exported_frames=_num(raw, "Total Exported Frames", int),
            rotation_type=rot_type, length_units=units,
            coordinate_space=raw.get("Coordinate Space"), raw=raw,
            rigid_bodies=tuple(self.poses["rigid body"][0]),
            rigid_body_markers=tuple(self.points[0][1]), markers=tuple(self.points[2][1]),
            groups=layout, has_timecode="timecode" in lead, n_columns=width,
            header_lines=axis_line, bones=tuple(self.poses["bone"][0]),
            bone_markers=tuple(self.points[1][1]))

    def _row1(self) -> tuple[dict, str]:
        first = self._next()
        if first is None:
            raise self.err("empty file: no Motive header", line=1)
        row1 = _row1_cells(first.lstrip("\ufeff"))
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
        return raw, version

    def _header_rows(self):
        """The rows after row 1 up to the axis row (a cell 'Frame', any case, among the
        first columns), and the axis row."""
        rows: list = []
        while True:
            line = self._next()
            if line is None:
                raise self.err("file ends inside the header: no axis row (Frame,Time,...) found",
                               line=self.lineno + 1, column=1)
            if not rows and not line.strip(_BLANK):
                continue  # row 2: only commas (and white space)
            row = make_row(line, self._rows)
            if not rows and not row.any_text(0):
                continue  # row 2 (empty or only commas)
            if any(c.lower() == "frame" for c in row.prefix(3)):
                return rows, row
            rows.append((self.lineno, row))
            if len(rows) > 8:
                raise self.err("no axis row (Frame,Time,...) within the header", column=1)

    def _lead(self, axis, axis_line: int) -> tuple[dict[str, int], int]:
        lead: dict[str, int] = {}
        n_lead = 0
        for j in range(axis.n):
            role = _LEADING.get(axis.cell(j).lower())
            if role is None:
                break
            lead[role] = j
            n_lead = j + 1
        if "frame" not in lead:
            raise self.err("axis row has no 'Frame' column", line=axis_line, column=1)
        if "time" not in lead:
            raise self.err("axis row has no 'Time' column after 'Frame'", line=axis_line,
                           column=lead["frame"] + 2)
        return lead, n_lead

    def _which_rows(self, rows, n_lead: int, axis_line: int):
        """{type, name, id[, parent]: (line, row)} and the Rotation/Position row."""
        labelled: dict = {}
        unlabelled: list = []
        for ln, row in rows:
            label = next((c.lower() for c in row.prefix(n_lead) if c), None)
            if label in _LABELS:
                labelled[label] = (ln, row)
            else:
                unlabelled.append((ln, row))
        kind_row = None
        if unlabelled and unlabelled[-1][1].has_word(_KIND_WORDS):
            kind_row = unlabelled.pop()
        if kind_row is None:
            raise self.err("missing header row naming Rotation/Position columns "
                           "(expected just before the axis row)", line=axis_line, column=1)
        if labelled:
            missing = [k for k in ("type", "name", "id") if k not in labelled]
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
        return labelled, kind_row

    def _poses(self, lay: Layout, rot_type: str, axis_line: int) -> dict:
        """Rigid bodies and bones, every pose column checked: {"rigid body" / "bone":
        (names, Position X, Y, Z columns (k, 3), Rotation X, Y, Z, W columns (k, 4),
        -1 where a body has no W)}.  A name already used is made name#ID."""
        cat = lay.category
        gs = np.flatnonzero((cat == RIGID_BODY) | (cat == BONE))
        cols = lay.columns(gs, _POSE_COLUMNS)
        need = cols[:, :7] if rot_type == "Quaternion" else cols[:, :6]
        bad = need < 0
        if not bad.any() and not rot_type and (cols[:, 6] >= 0).any():
            bad = cols[:, :7] < 0    # no Rotation Type, some body has a W: quaternions, every body needs W
        if bad.any():
            i = int(np.flatnonzero(bad.any(axis=1))[0])
            g = int(gs[i])
            kind, ax = _POSE_COLUMNS[int(np.flatnonzero(bad[i])[0])]
            raise self.err(f"{lay.type_of(g).lower()} {lay.names[g]!r} has no {kind} {ax} column",
                           line=axis_line, column=int(lay.starts[g]) + 1)
        all_names = lay.names
        names = [all_names[g] for g in gs.tolist()]
        if len(set(names)) < len(names):   # a name already used: name#ID
            used: set[str] = set()
            ids = lay.ids()
            for i, g in enumerate(gs.tolist()):
                if names[i] in used:
                    names[i] = f"{names[i]}#{ids[g]}"
                used.add(names[i])
        is_body = cat[gs] == RIGID_BODY
        if is_body.all() or not is_body.any():   # one kind only: no split
            empty = ([], cols[:0, :3], cols[:0, 3:])
            one = (names, cols[:, :3], cols[:, 3:])
            return {"rigid body": one, "bone": empty} if len(gs) and is_body[0] else \
                {"rigid body": empty, "bone": one}
        out = {}
        for kind, mine in (("rigid body", np.flatnonzero(is_body)), ("bone", np.flatnonzero(~is_body))):
            out[kind] = ([names[i] for i in mine.tolist()], cols[mine, :3], cols[mine, 3:])
        return out

    def _points(self, lay: Layout) -> list:
        """[(attribute, names, Position X, Y, Z columns (m, 3))] for rigid-body markers,
        bone markers and markers (Marker and Unlabeled): groups with all three."""
        xyz = lay.columns(None, _POSE_COLUMNS[:3])
        cat = np.where((xyz >= 0).all(axis=1), lay.category, 0)
        names = lay.names
        out = []
        for attr, c in (("rigid_body_markers", RIGID_BODY_MARKER), ("bone_markers", BONE_MARKER),
                        ("markers", MARKER)):
            gs = np.flatnonzero(cat == c)
            out.append((attr, [names[g] for g in gs.tolist()], xyz[gs]))
        return out


_POSE_COLUMNS = [("Position", a) for a in "XYZ"] + [("Rotation", a) for a in "XYZW"]


def _row1_cells(line: str) -> list[str]:
    """Row 1's cells, as :func:`_csv_row` gives them but for a trailing run of empty
    cells (a wide export pads row 1 with commas) cut to at most one."""
    if '"' in line:
        return _csv_row(line)
    cells = _csv_row(line.rstrip(_BLANK))
    if len(cells) % 2 and len(cells) < line.count(",") + 1:
        cells.append("")   # a key's empty value
    return cells


SMALL_FILE = 1 << 20     # read whole (no memory map) up to this size
COMPILED_MIN_BYTES = 8 << 20   # numba's start-up pays from this size (see motive_csv._scanner)


def _compiled_rows(size: int, force: bool = False):
    """:mod:`hil.sources.motive_rows` when it is already loaded (numba imported), the
    file is large enough for the data rows to load it anyway, or ``force``; else None
    (Python, also where numba does not import)."""
    if not force and "numba" not in sys.modules and size < COMPILED_MIN_BYTES:
        return None
    try:
        from hil.sources import motive_rows
    except ImportError:
        return None
    return motive_rows


def read_header(path: str | os.PathLike, compiled: bool | None = None):
    """(the parsed header, its metadata, the byte offset of the first data line, the
    file's bytes or None): a file of up to ``SMALL_FILE`` bytes is read whole, once,
    and its data rows are scanned from those bytes.  ``compiled``: split the header
    rows with the compiled helpers (None: when they pay, see :func:`_compiled_rows`)."""
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        data = f.read() if size <= SMALL_FILE else None
        if compiled is None:
            rows = _compiled_rows(size)
        else:
            rows = _compiled_rows(size, force=True) if compiled else None
        lines = _ByteLines(io.BytesIO(data) if data is not None else f)
        hdr = _Header(str(path), lines, rows)
        md = hdr.parse()
        return hdr, md, lines.offset, data


def read_motive_metadata(path: str | os.PathLike) -> MotiveMetadata:
    """Read only the header of a Motive CSV export."""
    return read_header(path)[1]
