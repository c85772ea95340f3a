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

Lines end as Python's universal newlines end them (``\\n``, ``\\r\\n``, ``\\r``),
so the scanner's line count is the text-mode reader's.
"""
from __future__ import annotations

import numpy as np

_POW10 = np.array([10.0 ** k for k in range(23)])
_MAX_EXACT = 1 << 53
_COMMA, _CR, _LF, _DOT, _MINUS, _QUOTE = 44, 13, 10, 46, 45, 34


def _scan_rows(buf, pos, n_lines, slots, out, pow10):
    """Parse up to ``n_lines`` lines of ``buf`` (uint8) from byte ``pos``.

    ``slots[j]``: the output column of file column j, or -1 to skip it; every
    line must have at least ``len(slots)`` cells (later cells are skipped).
    ``out``: (>= n_lines, n_out) float64, NaN for empty cells.
    Returns (lines read, byte position after them, ok).  With ok False, the
    values of the line it stopped on are undefined."""
    n = buf.shape[0]
    need = slots.shape[0]
    row = 0
    while row < n_lines and pos < n:
        j = 0
        while True:  # one cell per turn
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
                        return row, pos, False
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
                return row, pos, False
            if nd == 0:
                if neg or dot:
                    return row, pos, False
                v = np.nan
            else:
                if m > _MAX_EXACT or k > 22:
                    return row, pos, False
                v = m / pow10[k]
                if neg:
                    v = -v
            s = slots[j]
            if s >= 0:
                out[row, s] = v
            j += 1
            if c != _COMMA:
                break           # end of line
            pos += 1
            if j == need:      # every needed cell read: skip the rest of the line
                while pos < n:
                    c = buf[pos]
                    if c == _CR or c == _LF:
                        break
                    if c == _QUOTE:
                        return row, pos, False
                    pos += 1
                if pos >= n:
                    c = _LF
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


_JIT = None


def scan_rows(buf: np.ndarray, pos: int, n_lines: int, slots: np.ndarray, out: np.ndarray):
    """The compiled :func:`_scan_rows` (numba, cached on disk; compiled on first use)."""
    global _JIT
    if _JIT is None:
        import numba
        _JIT = numba.njit(cache=True, nogil=True, error_model="numpy")(_scan_rows)
    return _JIT(buf, pos, n_lines, slots, out, _POW10)
