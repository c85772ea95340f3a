"""Keep the garbage collector's full collections off a wall-clock loop.

A full (generation 2) collection walks every tracked object of the process.
In ``hil serve`` that is the whole imported stack (FastAPI, pydantic, numpy,
numba and its compiled kernels): measured on the lab twin at load 9-12, one
full collection took 0.6-1.1 s, all threads held (the GIL), and a hardware
trial's ticks started up to 1.08 s late.  A NatNet source (120 Hz, natnet's
decoder allocating per frame) reaches a full collection within a trial;
udp-json (fewer allocations) rarely does, hence "NatNet jitter" (issue 25).

:func:`freeze_once` collects once and then moves every object alive at that
moment (the imports, the loaded kernels) into the permanent generation
(``gc.freeze``): later collections walk only what was allocated since, so a
full collection costs milliseconds.  Objects allocated later are collected as
always; frozen ones that become garbage are freed by reference counting (a
frozen cycle that becomes garbage is kept: freezing once, at the first
hardware trial, before any trial state exists, bounds that to start-up objects).
"""
from __future__ import annotations

import gc
import threading

__all__ = ["freeze_once"]

_done = threading.Event()
_lock = threading.Lock()


def freeze_once() -> bool:
    """Collect, then freeze the heap; only the first call does anything (True then)."""
    with _lock:
        if _done.is_set():
            return False
        gc.collect()
        gc.freeze()
        _done.set()
        return True
