"""The Motive CSV reader's fast data-row scanner: plain decimal cells -> float64, compiled.

:func:`scan_rows` reads whole lines of bytes that hold only plain decimal
numbers (``-?digits[.digits]``) or empty cells, and gives up (``ok`` False) on
anything else: quotes, spaces, exponents, ``nan``, a sign alone, a blank line,
a row with fewer cells than needed, more than 18 digits.  The reader then
parses that chunk with its exact line-by-line parser, which reports errors by
line and column; so the scanner never has to be right about anything but plain
decimals, and for those it is exact: a decimal with mantissa m <= 2**53 and k <= 22
fraction digits is m / 10**k, one correctly rounded IEEE division of two exactly
representable numbers, which is the value ``float()`` gives for the same text.

Also here, for the same reader: :func:`row_cells`, the compiled helper that
splits a header row and compares its cells (:mod:`hil.sources.motive_layout`),
and the line ends of a chunk found a word at a time before the scan when the
lines hold many cells after the last one read (``scan_rows(..., wide=True)``:
the reader asks it when a third of the columns or more come after the last one
it reads, as in a skeleton export read for its bones only).

Imported on first use by the reader (numba's start-up is paid only by a process
that reads a Motive CSV's data rows).  Lines end as Python's universal newlines end them (``\\n``, ``\\r\\n``, ``\\r``),
so the scanner's line count is the text-mode reader's.
"""
from __future__ import annotations

import numba
import numpy as np

_POW10 = np.array([10.0 ** k for k in range(23)])
_MAX_EXACT = 1 << 53
_COMMA, _CR, _LF, _DOT, _MINUS, _QUOTE = 44, 13, 10, 46, 45, 34
_jit = numba.njit(cache=True, nogil=True, error_model="numpy")


@_jit
def _skip_cell(buf, pos, n):
    """Past one unused cell: (position of the byte after it, that byte or LF at the end,
    ok).  Quotes (the exact parser splits such a line differently) and non-ASCII bytes
    (it decodes UTF-8) are left to the exact parser."""
    while pos < n:
        c = buf[pos]
        if c == _COMMA or c == _CR or c == _LF:
            return pos, c, True
        if c == _QUOTE or c >= 128:
            return pos, c, False
        pos += 1
    return pos, _LF, True


@_jit
def _read_number(buf, pos, n, pow10):
    """One plain decimal cell from ``pos``: (position of the byte after it, that byte
    or LF at the end, value (NaN for an empty cell), ok)."""
    c = buf[pos] if pos < n else _LF
    neg = False
    if c == _MINUS:
        neg = True
        pos += 1
        c = buf[pos] if pos < n else _LF
    m = 0
    nd = 0
    k = 0
    dot = False
    while True:
        if 48 <= c <= 57:
            if nd == 18:
                return pos, c, 0.0, False
            m = m * 10 + (c - 48)
            nd += 1
            if dot:
                k += 1
        elif c == _DOT and not dot:
            dot = True
        else:
            break
        pos += 1
        c = buf[pos] if pos < n else _LF
    # c: the byte after the cell (or LF at the end of the buffer)
    if c != _COMMA and c != _CR and c != _LF:
        return pos, c, 0.0, False
    if nd == 0:
        return pos, c, np.nan, not (neg or dot)
    if m > _MAX_EXACT or k > 22:
        return pos, c, 0.0, False
    v = m / pow10[k]
    return pos, c, -v if neg else v, True


@_jit
def _skip_rest(buf, pos, n):
    """Past the rest of a line (to its CR or LF): (position, ok).  Quotes after the
    needed cells cannot move them (the exact parser's csv split agrees with a comma
    split up to the first quote); only non-ASCII bytes go to it, for it to check
    they are UTF-8."""
    high = 0
    while pos < n:
        c = buf[pos]
        if c == _CR or c == _LF:
            break
        high |= c
        pos += 1
    return pos, high < 128


def _scan_rows(buf, pos, n_lines, slots, out, ends, pow10):
    """Parse up to ``n_lines`` lines of ``buf`` (uint8) from byte ``pos``.

    ``slots[j]``: the output column of file column j, or -1 to skip it; every
    line must have at least ``len(slots)`` cells (later cells are skipped).
    ``out``: (>= n_lines, n_out) float64, NaN for empty cells.
    ``ends[r]`` (r < len(ends)): where line r ends (:func:`_line_ends`), for
    skipping the cells after the needed ones at once.
    Returns (lines read, byte position after them, ok).  With ok False, the
    values of the line it stopped on are undefined."""
    n = buf.shape[0]
    need = slots.shape[0]
    n_ends = ends.shape[0]
    row = 0
    while row < n_lines and pos < n:
        j = 0
        while True:  # one cell per turn
            s = slots[j]
            if s < 0:
                pos, c, ok = _skip_cell(buf, pos, n)
            else:
                pos, c, v, ok = _read_number(buf, pos, n, pow10)
                out[row, s] = v
            if not ok:
                return row, pos, False
            j += 1
            if c != _COMMA:
                break           # end of line
            pos += 1
            if j == need:      # every needed cell read: skip the rest of the line
                if row < n_ends:
                    pos = ends[row]
                    break
                pos, ok = _skip_rest(buf, pos, n)
                if not ok:
                    return row, pos, False
                break
        if j < need:
            return row, pos, False
        # the line end: \r\n, \r or \n (or the end of the buffer)
        if pos < n:
            if buf[pos] == _CR and pos + 1 < n and buf[pos + 1] == _LF:
                pos += 2
            else:
                pos += 1
        row += 1
    return row, pos, True


_BELOW = np.uint64(0x0E0E0E0E0E0E0E0E)   # 14 in every byte: CR (13) and LF (10) are below
_HIGH = np.uint64(0x8080808080808080)


@_jit
def _line_ends(buf, words, pos, n_lines, ends):
    """Where each of the next ``n_lines`` lines from ``pos`` ends (the position of its
    CR or LF, or the end of ``buf``), into ``ends``: how many lines were found before
    the end of ``buf`` or a line with a non-ASCII byte (those the scanner reads byte by
    byte).  ``words``: ``buf`` as 8-byte words, read a word at a time while none of its
    bytes is below 14 (CR, LF and a few controls) or non-ASCII."""
    n = buf.shape[0]
    n_words = words.shape[0]
    k = 0
    while k < n_lines and pos < n:
        while pos < n:
            if pos & 7 == 0 and (pos >> 3) < n_words:
                w = words[pos >> 3]
                if ((w - _BELOW) | w) & _HIGH == 0:
                    pos += 8
                    continue
            c = buf[pos]
            if c == _CR or c == _LF:
                break
            if c >= 128:
                return k
            pos += 1
        ends[k] = pos
        k += 1
        if pos + 1 < n and buf[pos] == _CR and buf[pos + 1] == _LF:
            pos += 2
        else:
            pos += 1
    return k


_scan_rows_jit = _jit(_scan_rows)
_NO_ENDS = np.empty(0, np.int64)


def scan_rows(buf, pos, n_lines, slots, out, wide=False):
    """:func:`_scan_rows`; ``wide``: the lines hold more cells than ``len(slots)``
    (their line ends are then found first, a word at a time)."""
    ends = _NO_ENDS
    if wide:
        n = len(buf)
        ends = np.empty(n_lines, np.int64)
        ends = ends[:_line_ends(buf, buf[:n - n % 8].view(np.uint64), pos, n_lines, ends)]
    return _scan_rows_jit(buf, pos, n_lines, slots, out, ends, _POW10)


# ------------------------------------------------------------ header rows
# The header's cells, for hil.sources.motive_layout: one ASCII line without
# quotes as (start, end) of each comma-separated cell with white space
# stripped as str.strip strips it (ASCII: space, \t, \n, \x0b, \x0c, \r, \x1c-\x1f),
# and which cells hold the same text.

@_jit
def _is_space(c):
    return c == 32 or 9 <= c <= 13 or 28 <= c <= 31


@_jit
def _strip(buf, s, e):
    """The bounds of buf[s:e] without white space at either end."""
    while s < e and _is_space(buf[s]):
        s += 1
    while e > s and _is_space(buf[e - 1]):
        e -= 1
    return s, e


@_jit
def split_cells(buf, k, width=0):
    """(starts, ends): the stripped bounds of the ``k`` comma-separated cells of ``buf``
    (``k``: its commas + 1), then empty cells (0, 0) up to ``width``."""
    n = buf.shape[0]
    starts = np.zeros(max(k, width), np.int64)
    ends = np.zeros(max(k, width), np.int64)
    j = 0
    a = 0
    for i in range(n):
        if buf[i] == _COMMA:
            starts[j], ends[j] = _strip(buf, a, i)
            j += 1
            a = i + 1
    starts[j], ends[j] = _strip(buf, a, n)
    return starts, ends


@numba.njit(cache=True, nogil=True, inline="always")
def _eq(buf, sa, la, sb, lb):
    """buf[sa:sa + la] == buf[sb:sb + lb]."""
    if la != lb:
        return False
    for k in range(la):
        if buf[sa + k] != buf[sb + k]:
            return False
    return True


@_jit
def cell_changes(buf, starts, ends, width):
    """ch[j] (j < width): cell j differs from cell j - 1 (cells past the row are
    empty: ``starts``, ``ends`` hold (0, 0) for them, or end before); ch[0] True."""
    n = min(starts.shape[0], width)
    ch = np.zeros(width, np.bool_)
    ch[0] = True
    for j in range(1, n):
        ch[j] = not _eq(buf, starts[j], ends[j] - starts[j], starts[j - 1], ends[j - 1] - starts[j - 1])
    if 0 < n < width:
        ch[n] = ends[n - 1] > starts[n - 1]   # the last cell, then empty ones
    return ch


@_jit
def _pack(buf, s, ln):
    """Up to the first and the last 8 bytes of buf[s:s + ln] as two integers."""
    head = 0
    tail = 0
    for k in range(min(ln, 8)):
        head = (head << 8) | buf[s + k]
        tail = (tail << 8) | buf[s + ln - 1 - k]
    return head, tail


@_jit
def cell_codes(buf, starts, ends, width, most):
    """(codes, firsts, count): codes[j] numbers the distinct texts of cells 0 ..
    width - 1 by first appearance (``starts``, ``ends``: one per cell up to ``width``,
    (0, 0) past the row), firsts[c] is the first cell holding text c; count -1 when
    there are more than ``most`` texts."""
    codes = np.empty(width, np.int64)
    firsts = np.empty(most, np.int64)
    fs = np.empty(most, np.int64)   # text c: start, length, first and last 8 bytes
    fl = np.empty(most, np.int64)
    fh = np.empty(most, np.int64)
    ft = np.empty(most, np.int64)
    count = 0
    for j in range(width):
        s = starts[j]
        ln = ends[j] - s
        if j > 0:
            p = codes[j - 1]
            if ln == fl[p] and _eq(buf, s, ln, fs[p], ln):
                codes[j] = p   # as the cell before (runs of one Type, kind)
                continue
        h, t = _pack(buf, s, ln)
        c = 0
        while c < count:
            if fl[c] == ln and fh[c] == h and ft[c] == t and (ln <= 16 or _eq(buf, s, ln, fs[c], ln)):
                break
            c += 1
        if c == count:
            if count == most:
                return codes, firsts, -1
            firsts[count] = j
            fs[count] = s
            fl[count] = ln
            fh[count] = h
            ft[count] = t
            count += 1
        codes[j] = c
    return codes, firsts[:count], count


@_jit
def row_cells(buf, k, width, most):
    """What the layout asks of one header row of ``k`` cells, in one call: (starts,
    ends) of its cells (:func:`split_cells`, padded to ``width``), and either (most >
    0: a row of few texts, Type, kind, axis) :func:`cell_codes` or (most 0)
    :func:`cell_changes` over ``width``: (starts, ends, changes, codes, firsts, count),
    the other two empty (count -2 when not asked)."""
    starts, ends = split_cells(buf, k, width)
    if most > 0:
        codes, firsts, count = cell_codes(buf, starts, ends, width, most)
        return starts, ends, np.zeros(0, np.bool_), codes, firsts, count
    ch = cell_changes(buf, starts, ends, width)
    return starts, ends, ch, np.zeros(0, np.int64), np.zeros(0, np.int64), -2


@_jit
def column_groups(ch, tc, typed, kac, n_lead, width, n_codes):
    """The asset groups of a header, as :class:`hil.sources.motive_layout.Layout` finds
    them with numpy (a test compares the two): runs of columns from ``n_lead`` where
    neither ``ch`` (Name, ID or Parent changes) nor the Type code ``tc`` changes, runs of
    a Type with ``typed[code]`` False skipped, a new group at each (kind, axis) code
    ``kac`` repeated within one.  (starts, ends, matrix[group, code] = column or -1)."""
    starts = np.empty(width, np.int64)
    ends = np.empty(width, np.int64)
    seen = np.full(max(n_codes, 1), -1, np.int64)   # the last group each code was seen in
    g = -1
    keep = False
    for j in range(n_lead, width):
        new_run = j == n_lead or ch[j] or tc[j] != tc[j - 1]
        if new_run:
            keep = typed[tc[j]]
        if not keep:
            continue
        code = kac[j]
        if new_run or seen[code] == g:
            g += 1
            starts[g] = j
        seen[code] = g
        ends[g] = j + 1
    n = g + 1
    matrix = np.full((n, n_codes), -1, np.int64)
    for gg in range(n):
        for j in range(starts[gg], ends[gg]):
            matrix[gg, kac[j]] = j
    return starts[:n].copy(), ends[:n].copy(), matrix


# ------------------------------------------------------------ block terms
# The element-wise terms of MotiveCsvSource._block for quaternion poses in one
# pass: the same float operations in the same order as the numpy expressions of
# hil.sources.motive_floor, so the same values to the bit wherever the pose is
# valid (every cell finite; a lost body's values are NaN either way).  A 31-row
# block of 51 bones is otherwise some 30 numpy calls on small arrays.

@_jit
def pose_terms(arr, rot_ix, pos_ix, u, up_y, c, s, k, ox, oy):
    """(atan2 numerator, atan2 denominator, x, y, valid), each (n, bodies), of quaternion
    poses: ``yaw_from_quaternion``'s terms and ``FloorTransform.to_floor``'s x, y."""
    n, m = arr.shape[0], rot_ix.shape[0]
    num, den = np.empty((n, m)), np.empty((n, m))
    x, y = np.empty((n, m)), np.empty((n, m))
    valid = np.empty((n, m), np.bool_)
    for i in range(n):
        for j in range(m):
            qx, qy = arr[i, rot_ix[j, 0]], arr[i, rot_ix[j, 1]]
            qz, qw = arr[i, rot_ix[j, 2]], arr[i, rot_ix[j, 3]]
            X, Y, Z = arr[i, pos_ix[j, 0]] * u, arr[i, pos_ix[j, 1]] * u, arr[i, pos_ix[j, 2]] * u
            den[i, j] = qw * qw + qx * qx - qy * qy - qz * qz
            if up_y:
                num[i, j] = -(2.0 * (qx * qz - qw * qy))
                fx, fy = X, -Z
            else:
                num[i, j] = 2.0 * (qx * qy + qw * qz)
                fx, fy = X, Y
            x[i, j] = ox + k * (c * fx - s * fy)
            y[i, j] = oy + k * (s * fx + c * fy)
            valid[i, j] = (np.isfinite(X) and np.isfinite(Y) and np.isfinite(Z) and np.isfinite(qx)
                           and np.isfinite(qy) and np.isfinite(qz) and np.isfinite(qw))
    return num, den, x, y, valid
