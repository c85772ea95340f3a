"""Motive CSV header rows as cells, and the column layout they describe, in arrays.

Part of the Motive CSV reader (:mod:`hil.sources.motive_header` reads the header
rows; this module holds the per-column work).  A 767-column export has about
190 assets: building a Python object per column (or per asset) is most of the
cost of opening a short take, so the layout is kept as arrays (a code per
column, a column per asset and (kind, axis)) and the :class:`ColumnGroup` objects
of ``MotiveMetadata.groups`` are built only when someone asks for them.

A header line is a :class:`_PyRow` (its cells split and stripped in Python, the
reference) or, when the compiled helpers of :mod:`hil.sources.motive_rows` are
in use and the line is ASCII without quotes, a :class:`_FastRow` (cell bounds,
"same text as the cell before" and "which distinct text" computed from the
bytes, compiled; strings made only for the cells asked for).  Both answer the
same questions with the same answers (tests compare them).
"""
from __future__ import annotations

import csv
import operator
from dataclasses import dataclass

import numpy as np


def _csv_row(line: str) -> list[str]:
    """The cells of one header line, stripped of surrounding white space (stripping
    every cell costs less than looking for white space first: on a 767-column row,
    30 us against 100 us)."""
    if not line.strip():
        return []
    cells = next(csv.reader([line])) if '"' in line else line.split(",")
    return [c.strip() for c in cells]


class _PyRow:
    """One header line's cells, split and stripped in Python (cells past the row: "")."""

    __slots__ = ("cells", "n")

    def __init__(self, line: str):
        self.cells = _csv_row(line)
        self.n = len(self.cells)

    def cell(self, j: int) -> str:
        return self.cells[j] if j < self.n else ""

    def prefix(self, k: int) -> list[str]:
        return self.cells[:k]

    def at(self, js) -> list[str]:
        cells, n = self.cells, self.n
        return [cells[j] if j < n else "" for j in np.asarray(js).tolist()]

    def any_text(self, j0: int) -> bool:
        return any(self.cells[j0:])

    def has_word(self, words) -> bool:
        return any(w in c.lower() for c in self.cells for w in words)

    def _padded(self, width: int) -> list[str]:
        return self.cells[:width] + [""] * (width - self.n)

    def changes(self, width: int) -> np.ndarray:
        if not self.n:   # an absent row (no Parent row): no change anywhere
            ch = np.zeros(width, bool)
            ch[:1] = True
            return ch
        c = self._padded(width)
        return np.array([True] + list(map(operator.ne, c[1:], c[:-1])), bool)[:width]

    def codes(self, width: int) -> tuple[np.ndarray, list[str]]:
        return _dedupe(self._padded(width))


class _FastRow:
    """One ASCII header line without quotes and not blank: its first cells read in
    Python, the whole row (cell bounds, changes, codes) by one call of the compiled
    :func:`~hil.sources.motive_rows.row_cells` when the layout asks."""

    __slots__ = ("line", "n", "_rows", "_width", "_s", "_e", "_ch", "_codes", "_firsts", "_count")

    def __init__(self, line: str, rows):
        self.line = line
        self._rows = rows
        self._width = -1
        self.n = line.count(",") + 1

    def _cells(self, width: int, codes: bool = False) -> None:
        """Compute the row for ``width`` columns: its cells and their codes (asked only of
        rows with few texts: Type, kind and axis) or their changes (the others)."""
        width = max(width, self.n)
        if width != self._width or codes != (self._count != -2):
            buf = np.frombuffer(self.line.encode("ascii"), np.uint8)
            self._s, self._e, self._ch, self._codes, self._firsts, self._count = \
                self._rows.row_cells(buf, self.n, width, 64 if codes else 0)
            self._width = width

    def cell(self, j: int) -> str:
        return self.prefix(j + 1)[j] if j < self.n else ""

    def prefix(self, k: int) -> list[str]:
        line, out, a = self.line, [], 0
        for _ in range(k):   # (not split(",", k): it would copy the rest of a long line)
            b = line.find(",", a)
            if b < 0:
                out.append(line[a:].strip())
                break
            out.append(line[a:b].strip())
            a = b + 1
        return out

    def at(self, js) -> list[str]:
        if self._width < 0:   # nothing asked yet: the cells
            self._cells(self.n)
        js = np.asarray(js, np.int64)
        line = self.line
        if (js < self.n).all():
            return [line[a:b] for a, b in zip(self._s[js].tolist(), self._e[js].tolist())]
        return [line[self._s[j]:self._e[j]] if j < self.n else "" for j in js.tolist()]

    def any_text(self, j0: int) -> bool:
        """A cell j0 or after holds text: the line holds a character that is not a comma
        or white space after its j0-th comma."""
        line, a = self.line, 0
        for _ in range(j0):
            a = line.find(",", a) + 1
            if a == 0:
                return False
        return len(line.rstrip(_BLANK)) > a

    def has_word(self, words) -> bool:
        low = self.line.lower()   # a word holds no comma: in the line is in a cell
        return any(w in low for w in words)

    def changes(self, width: int) -> np.ndarray:
        self._cells(width)
        return self._ch[:width]

    def codes(self, width: int) -> tuple[np.ndarray, list[str]]:
        self._cells(width, codes=True)
        if self._count < 0:   # many distinct texts: a dict is quicker than pairwise compares
            return _PyRow(self.line).codes(width)
        return self._codes[:width], self.at(self._firsts)


_BLANK = ", \t\n\r\x0b\x0c\x1c\x1d\x1e\x1f"   # commas and ASCII white space


def make_row(line: str, rows=None):
    """The row of ``line``: fast when ``rows`` (:mod:`hil.sources.motive_rows`) is given
    and the line is ASCII without quotes and not blank."""
    if rows is not None and line.isascii() and '"' not in line and line.strip():
        return _FastRow(line, rows)
    return _PyRow(line)


# ------------------------------------------------------------- the layout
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
    """A ColumnGroup without the frozen dataclass's per-field ``object.__setattr__``."""
    g = object.__new__(ColumnGroup)
    g.__dict__.update(type=type_, name=name, id=id_, parent=parent, columns=columns)
    return g


_KINDS = {"rotation": "Rotation", "position": "Position"}   # read in any case
_CATEGORY = {"rigid body": 1, "bone": 2, "rigid body marker": 3, "bone marker": 4,
             "marker": 5, "unlabeled": 5, "unlabeled marker": 5}
RIGID_BODY, BONE, RIGID_BODY_MARKER, BONE_MARKER, MARKER = 1, 2, 3, 4, 5


def _dedupe(values: list[str]) -> tuple[np.ndarray, list[str]]:
    """(code of each value among the distinct ones, the distinct ones)."""
    seen: dict[str, int] = {}
    return np.array([seen.setdefault(v, len(seen)) for v in values], np.int64), list(seen)


class Layout:
    """The assets of a header: group g spans columns ``starts[g]`` .. ``ends[g]`` - 1,
    has type ``type_of(g)``, ``names[g]``, ``category[g]`` (RIGID_BODY ... MARKER, 0 for
    other types) and ``matrix[g, code]`` = the column of each (kind, axis) code, -1
    where it has none."""

    def __init__(self, labelled: dict, kind_row, axis, n_lead: int, width: int, rows=None):
        empty = _PyRow("")
        T, N, I, P = (labelled[k][1] if k in labelled else empty for k in ("type", "name", "id", "parent"))
        self._rows = (T, N, I, P)
        kc, kv = kind_row.codes(width)
        ac, av = axis.codes(width)
        kmap, self.kinds = _dedupe([_KINDS.get(k.lower(), k) for k in kv])
        amap, self.axes = _dedupe([a.upper() for a in av])
        n_ax = len(self.axes)
        kac = kmap[kc] * n_ax + amap[ac]
        tc, tv = T.codes(width)
        ch = N.changes(width) | I.changes(width) | P.changes(width)
        typed = np.array([v != "" for v in tv])   # an empty type: padding
        n_codes = len(self.kinds) * n_ax
        if rows is not None:   # the same groups, compiled
            starts, ends, self.matrix = rows.column_groups(ch, tc, typed, kac, n_lead, width, n_codes)
        else:
            ch[1:] |= tc[1:] != tc[:-1]
            ch[n_lead] = True
            b = np.flatnonzero(ch[n_lead:]) + n_lead
            e = np.append(b[1:], width)
            b, e = b[typed[tc[b]]], e[typed[tc[b]]]
            starts, ends, gid, cols = _split_repeats(b, e, kac, n_codes)
            self.matrix = np.full((len(starts), n_codes), -1, np.int64)
            self.matrix[gid, kac[cols]] = cols
        self.starts, self.ends = starts, ends
        self._kac = kac
        self._type_values, self._type_codes = tv, tc[starts]
        cat = np.array([_CATEGORY.get(v.lower(), 0) for v in tv], np.int64)
        self.category = cat[self._type_codes]
        self.names = N.at(starts)

    def code(self, kind: str, axis: str) -> int:
        try:
            return self.kinds.index(kind) * len(self.axes) + self.axes.index(axis)
        except ValueError:
            return -1

    def columns(self, groups: np.ndarray | None, pairs) -> np.ndarray:
        """(len(groups), len(pairs)): the column of each (kind, axis) of each group (None:
        every group), -1 if none."""
        codes = [self.code(k, a) for k, a in pairs]
        m = self.matrix if groups is None else self.matrix[groups]
        out = m[:, [max(c, 0) for c in codes]]
        if min(codes) < 0:
            out[:, [c < 0 for c in codes]] = -1
        return out

    def type_of(self, g: int) -> str:
        return self._type_values[self._type_codes[g]]

    def ids(self) -> list[str]:
        return self._rows[2].at(self.starts)

    def column_groups(self) -> tuple[ColumnGroup, ...]:
        """Every group as a :class:`ColumnGroup` (built on demand)."""
        T, N, I, P = self._rows
        starts = self.starts
        ids, parents = I.at(starts), P.at(starts)
        pairs = [(k, a) for k in self.kinds for a in self.axes]
        kac = self._kac.tolist()
        types = [self._type_values[c] for c in self._type_codes.tolist()]
        return tuple(_group(t, n, i, p, {pairs[kac[j]]: j for j in range(a, b)})
                     for t, n, i, p, a, b in zip(types, self.names, ids, parents,
                                                 starts.tolist(), self.ends.tolist()))


def _spans(b: np.ndarray, e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(span index, column) of every column of the spans [b, e), in order."""
    lengths = e - b
    first = np.repeat(b - (np.cumsum(lengths) - lengths), lengths)
    return np.repeat(np.arange(len(b)), lengths), np.arange(int(lengths.sum())) + first


def _split_repeats(b: np.ndarray, e: np.ndarray, kac: np.ndarray, n_codes: int):
    """Runs [b, e) of one (Type, Name, ID, Parent) -> groups (starts, ends, and the
    group and column of each of their columns): a run in which a (kind, axis)
    repeats holds several assets of the same name, a new one starting at each repeat."""
    rid, cols = _spans(b, e)
    counts = np.bincount(rid * n_codes + kac[cols], minlength=len(b) * n_codes)
    if not len(counts) or counts.max() < 2:
        return b, e, rid, cols
    repeats = (counts.reshape(len(b), n_codes) > 1).any(axis=1)
    starts, ends = [], []
    for r, (a, z) in enumerate(zip(b.tolist(), e.tolist())):
        if repeats[r]:
            seen: set[int] = set()
            for j in range(a, z):
                if kac[j] in seen:
                    starts.append(a)
                    ends.append(j)
                    a, seen = j, set()
                seen.add(kac[j])
        starts.append(a)
        ends.append(z)
    b, e = np.array(starts, np.int64), np.array(ends, np.int64)
    return (b, e) + _spans(b, e)
