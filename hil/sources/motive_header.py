"""Motive CSV header rows -> :class:`MotiveMetadata` (what the export holds, and where).

Part of the Motive CSV reader (:mod:`hil.sources.motive_csv`, whose docstring
describes the format versions and header layouts accepted).
"""
from __future__ import annotations

import csv
import os
from dataclasses import dataclass
from typing import IO, Iterator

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
