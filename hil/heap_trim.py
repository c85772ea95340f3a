"""Give the C heap's freed pages back to the system after a trial.

A hardware trial's rerun stream (its batcher, file writer and gRPC server,
all native threads) allocates and frees tens of MB in glibc's per-thread
arenas.  Everything is freed when the trial's recorder closes (the server
shuts down, its threads end), but glibc keeps freed memory that sits below
a still-used chunk of an arena instead of returning it, so the idle server's
RSS crept up ~40 KB per hardware trial with nothing leaked (a standalone
recorder loop shows the same creep and loses it on ``malloc_trim``).
``malloc_trim(0)`` returns every arena's free pages; it is called once a trial
has been released, never from a trial loop.  Elsewhere than glibc: a no-op.
"""
from __future__ import annotations

import ctypes
import ctypes.util

_trim = None


def _load():
    global _trim
    if _trim is None:
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            _trim = libc.malloc_trim
            _trim.argtypes, _trim.restype = [ctypes.c_size_t], ctypes.c_int
        except (OSError, AttributeError):
            _trim = False
    return _trim


def release_free_heap() -> bool:
    """Return the C heap's free pages to the system; False where there is no glibc."""
    trim = _load()
    if not trim:
        return False
    trim(0)
    return True
