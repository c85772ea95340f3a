"""Motive CSV header rows -> :class:`MotiveMetadata` (what the export holds, and where).

Part of the Motive CSV reader (:mod:`hil.sources.motive_csv`, whose docstring
describes the format versions and header layouts accepted).
"""
from __future__ import annotations

import codecs
import csv
import itertools
import os
from dataclasses import dataclass
from typing import Iterator

from hil.sources.motive_floor import _UNIT_SCALE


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


def _group(type_: str, name: str, id_: str, parent: str, columns: dict) -> ColumnGroup:
    """A ColumnGroup without the frozen dataclass's per-field ``object.__setattr__``
    (a 767-column export has about 190 groups: a fifth of its header time)."""
    g = object.__new__(ColumnGroup)
    g.__dict__.update(type=type_, name=name, id=id_, parent=parent, columns=columns)
    return g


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
    bone_markers: tuple[str, ...] = ()  # where a skeleton puts its markers (Type "Bone Marker")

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
_MARKER_TYPES = {"marker", "rigid body marker", "bone marker", "unlabeled", "unlabeled marker"}
_KIND_WORDS = ("position", "rotation", "marker", "error", "quality")
_KINDS = {"rotation": "Rotation", "position": "Position"}   # read in any case


def _csv_row(line: str) -> list[str]:
    """The cells of one header line, stripped of surrounding white space (stripping
    every cell costs less than looking for white space first: on a 767-column row,
    30 us against 100 us)."""
    if not line.strip():
        return []
    cells = next(csv.reader([line])) if '"' in line else line.split(",")
    return [c.strip() for c in cells]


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
            self._check.decode(more, final=not more)  # not UTF-8: fail here, as a text file would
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
        raw, version = self._row1()
        rows, axis = self._header_rows()
        axis_line = self.lineno
        lead, n_lead = self._lead(axis, axis_line)
        width = max([len(axis)] + [len(c) for _, c in rows])
        if not any(c.strip() for c in axis[n_lead:]) and \
                not any(c.strip() for _, cells in rows for c in cells[n_lead:]):
            raise self.err("this file holds no rigid bodies or markers (no asset columns after "
                           "Frame and Time): export them from Motive", line=axis_line,
                           column=n_lead + 1)
        labelled, kind_row = self._which_rows(rows, n_lead, axis_line)
        groups = _groups(labelled, kind_row[1], axis, n_lead, width)
        rot_type = raw.get("Rotation Type") or ""
        units = raw.get("Length Units") or "Meters"
        if units.lower() not in _UNIT_SCALE:
            raise self.err(f"unknown Length Units {units!r}", line=1)
        if rot_type and rot_type != "Quaternion" and sorted(rot_type.upper()) != ["X", "Y", "Z"]:
            raise self.err(f"unknown Rotation Type {rot_type!r}", line=1)
        bodies, bones, rbm, bmk, mk = self._assets(groups, rot_type, axis_line)
        if not rot_type:
            rot_type = "Quaternion" if any(g.col("Rotation", "W") is not None for _, g in bodies + bones) \
                else "XYZ"
        self.lead, self.bodies, self.bones = lead, bodies, bones
        self.rbm, self.bmk, self.mk = rbm, bmk, mk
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
            header_lines=axis_line, bones=tuple(n for n, _ in bones),
            bone_markers=tuple(g.name for g in bmk))

    def _row1(self) -> tuple[dict, str]:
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
        return raw, version

    def _header_rows(self) -> tuple[list[tuple[int, list[str]]], list[str]]:
        """The rows after row 1 up to the axis row (a cell 'Frame', any case, among the
        first columns), and the axis row's cells."""
        rows: list[tuple[int, list[str]]] = []
        while True:
            line = self._next()
            if line is None:
                raise self.err("file ends inside the header: no axis row (Frame,Time,...) found",
                               line=self.lineno + 1, column=1)
            cells = _csv_row(line)
            if not rows and not any(c.strip() for c in cells):
                continue  # row 2 (empty or only commas)
            if any(c.strip().lower() == "frame" for c in cells[:3]):
                return rows, [c.strip() for c in cells]
            rows.append((self.lineno, cells))
            if len(rows) > 8:
                raise self.err("no axis row (Frame,Time,...) within the header", column=1)

    def _lead(self, axis: list[str], axis_line: int) -> tuple[dict[str, int], int]:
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
        return lead, n_lead

    def _which_rows(self, rows, n_lead: int, axis_line: int):
        """{type, name, id[, parent]: (line, cells)} and the Rotation/Position row."""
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

    def _assets(self, groups, rot_type: str, axis_line: int):
        """Rigid bodies and bones ((name, group): every pose column checked), rigid-body
        markers, bone markers and markers (groups with a Position X, Y, Z)."""
        bodies, bones, rbm, bmk, mk = [], [], [], [], []
        used = set()
        marker_lists = {"rigid body marker": rbm, "bone marker": bmk}
        for g in groups:
            t = g.type.lower()
            cols = g.columns
            if t in ("rigid body", "bone"):
                name = g.name if g.name not in used else f"{g.name}#{g.id}"
                used.add(name)
                want = "XYZW" if (rot_type or "Quaternion") == "Quaternion" else "XYZ"
                if not rot_type:
                    want = "XYZW" if ("Rotation", "W") in cols else "XYZ"
                missing = [("Position", a) for a in "XYZ" if ("Position", a) not in cols] + \
                    [("Rotation", a) for a in want if ("Rotation", a) not in cols]
                if missing:
                    raise self.err(f"{t} {g.name!r} has no {' '.join(missing[0])} column",
                                   line=axis_line, column=min(cols.values()) + 1)
                (bodies if t == "rigid body" else bones).append((name, g))
            elif t in _MARKER_TYPES and ("Position", "X") in cols and ("Position", "Y") in cols \
                    and ("Position", "Z") in cols:
                marker_lists.get(t, mk).append(g)
        return bodies, bones, rbm, bmk, mk


def _padded(cells: list[str], width: int) -> list[str]:
    return cells[:width] + [""] * (width - len(cells))


def _groups(labelled, kind_cells, axis, n_lead: int, width: int) -> list[ColumnGroup]:
    """Consecutive columns of one asset (same Type, Name, ID, Parent), each
    (kind, axis) once, as groups; kinds and axes in canonical case."""
    empty = [""] * width
    T, N, I, P = (_padded(labelled[k][1], width) if k in labelled else empty
                  for k in ("type", "name", "id", "parent"))
    K, A = _padded(kind_cells, width), _padded(axis, width)
    canon = {k: _KINDS.get(k.lower(), k) for k in set(K)}
    if any(k != v for k, v in canon.items()):
        K = [canon[k] for k in K]
    if any(a != a.upper() for a in set(A)):
        A = [a.upper() for a in A]
    keys = list(zip(T, N, I, P))
    groups: list[ColumnGroup] = []
    for key, run in itertools.groupby(range(n_lead, width), keys.__getitem__):
        if not key[0]:
            continue  # padding
        js = list(run)
        a, b = js[0], js[-1] + 1
        cols = dict(zip(zip(K[a:b], A[a:b]), js))
        if len(cols) == b - a:
            groups.append(_group(*key, cols))
            continue
        cols = {}   # a (kind, axis) repeats: a new asset of the same name starts there
        for j in js:
            if (K[j], A[j]) in cols:
                groups.append(_group(*key, cols))
                cols = {}
            cols[(K[j], A[j])] = j
        groups.append(_group(*key, cols))
    return groups


def read_header(path: str | os.PathLike) -> tuple[_Header, MotiveMetadata, int]:
    """The parsed header, its metadata and the byte offset of the first data line."""
    with open(path, "rb") as f:
        lines = _ByteLines(f)
        hdr = _Header(str(path), lines)
        md = hdr.parse()
        return hdr, md, lines.offset


def read_motive_metadata(path: str | os.PathLike) -> MotiveMetadata:
    """Read only the header of a Motive CSV export."""
    return read_header(path)[1]
